"""Triangle meshes as numpy arrays: primitives, checks and ray casts (OBJ/PLY files: mesh_io.py).

Everything here is plain numpy so the phantom builder stays fast (one phantom in a few tens of
milliseconds) and testable without Drake.

Conventions: vertices (V, 3) float64 in metres, faces (F, 3) int64 indices into the vertices, wound
counter-clockwise seen from outside, so that the face normal ``(b - a) x (c - a)`` points outwards.
"""

from __future__ import annotations

import functools
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from lapclip.systems.geometry import rotation_minimizing_frames

# Vertices are stored rounded to this many decimals (1 micrometre) so a written and re-read mesh is
# bit-identical to the one in memory, and OBJ text is byte-identical per seed.
DECIMALS = 6


class MeshError(ValueError):
    """A mesh that cannot be used (empty, degenerate, unreadable)."""


@dataclass
class TriMesh:
    """A triangle mesh.

    Attributes:
        vertices: (V, 3) float64, metres, in the frame of whoever owns it (the phantom frame P).
        faces: (F, 3) int64 vertex indices, counter-clockwise seen from outside.
        name: file stem used when the mesh is written (``liver`` -> ``liver.obj``).
        source: the file this exact mesh was read from or written to, if any (renderers may use it
            instead of passing the mesh in memory).
    """

    vertices: np.ndarray
    faces: np.ndarray
    name: str = "mesh"
    source: Path | None = field(default=None, repr=False, compare=False)
    _normals: np.ndarray | None = field(default=None, repr=False, compare=False)

    def __post_init__(self):
        self.vertices = np.ascontiguousarray(self.vertices, dtype=np.float64).reshape(-1, 3)
        self.faces = np.ascontiguousarray(self.faces, dtype=np.int64).reshape(-1, 3)

    @property
    def face_normals(self) -> np.ndarray:
        """(F, 3) unnormalised face normals (length = twice the triangle area)."""
        v = self.vertices
        f = self.faces
        return np.cross(v[f[:, 1]] - v[f[:, 0]], v[f[:, 2]] - v[f[:, 0]])

    @property
    def vertex_normals(self) -> np.ndarray:
        """(V, 3) unit area-weighted vertex normals (outward for an outward-wound mesh)."""
        if self._normals is None:
            n = np.zeros_like(self.vertices)
            fn = self.face_normals
            for k in range(3):
                np.add.at(n, self.faces[:, k], fn)
            length = np.linalg.norm(n, axis=1, keepdims=True)
            self._normals = n / np.maximum(length, 1e-300)
        return self._normals

    def transformed(self, R: np.ndarray, p: np.ndarray, name: str | None = None) -> TriMesh:
        """The mesh with vertices ``R @ v + p`` (R a rotation, so the winding stays outward)."""
        return TriMesh(self.vertices @ np.asarray(R).T + np.asarray(p), self.faces.copy(),
                       name or self.name)

    def rounded(self) -> TriMesh:
        return TriMesh(np.round(self.vertices, DECIMALS), self.faces, self.name)

    @property
    def area(self) -> float:
        return 0.5 * float(np.linalg.norm(self.face_normals, axis=1).sum())

    @property
    def volume(self) -> float:
        """Signed enclosed volume (m^3); positive for a closed, outward-wound mesh."""
        v = self.vertices
        f = self.faces
        return float(np.einsum("ij,ij->i", v[f[:, 0]], np.cross(v[f[:, 1]], v[f[:, 2]])).sum() / 6.0)

    def bounds(self) -> tuple[np.ndarray, np.ndarray]:
        return self.vertices.min(axis=0), self.vertices.max(axis=0)


def merge(meshes: list[TriMesh], name: str) -> TriMesh:
    """One mesh holding all given meshes as separate components."""
    verts, faces, offset = [], [], 0
    for m in meshes:
        verts.append(m.vertices)
        faces.append(m.faces + offset)
        offset += len(m.vertices)
    return TriMesh(np.concatenate(verts), np.concatenate(faces), name)


# ---------------------------------------------------------------------------------------------
# Primitives.


@functools.lru_cache(maxsize=8)
def _icosphere(level: int) -> tuple[np.ndarray, np.ndarray]:
    t = (1.0 + 5.0 ** 0.5) / 2.0
    v = np.array([[-1, t, 0], [1, t, 0], [-1, -t, 0], [1, -t, 0], [0, -1, t], [0, 1, t],
                  [0, -1, -t], [0, 1, -t], [t, 0, -1], [t, 0, 1], [-t, 0, -1], [-t, 0, 1]], float)
    f = np.array([[0, 11, 5], [0, 5, 1], [0, 1, 7], [0, 7, 10], [0, 10, 11], [1, 5, 9], [5, 11, 4],
                  [11, 10, 2], [10, 7, 6], [7, 1, 8], [3, 9, 4], [3, 4, 2], [3, 2, 6], [3, 6, 8],
                  [3, 8, 9], [4, 9, 5], [2, 4, 11], [6, 2, 10], [8, 6, 7], [9, 8, 1]], np.int64)
    v /= np.linalg.norm(v, axis=1, keepdims=True)
    for _ in range(level):
        edges = np.sort(np.concatenate([f[:, [0, 1]], f[:, [1, 2]], f[:, [2, 0]]]), axis=1)
        uniq, inv = np.unique(edges, axis=0, return_inverse=True)
        mid = v[uniq[:, 0]] + v[uniq[:, 1]]
        mid /= np.linalg.norm(mid, axis=1, keepdims=True)
        m = inv.reshape(3, -1).T + len(v)  # midpoints of edges (01, 12, 20) per face
        v = np.concatenate([v, mid])
        a, b, c = f[:, 0], f[:, 1], f[:, 2]
        m01, m12, m20 = m[:, 0], m[:, 1], m[:, 2]
        f = np.concatenate([np.stack([a, m01, m20], 1), np.stack([b, m12, m01], 1),
                            np.stack([c, m20, m12], 1), np.stack([m01, m12, m20], 1)])
    v.setflags(write=False)
    f.setflags(write=False)
    return v, f


def icosphere(level: int = 3) -> TriMesh:
    """Unit sphere; level 2: 162 vertices, 3: 642, 4: 2562."""
    v, f = _icosphere(level)
    return TriMesh(v.copy(), f.copy(), "sphere")


def box(size: np.ndarray | tuple, name: str = "box") -> TriMesh:
    """Axis-aligned box centred on the origin with edge lengths ``size`` (3,), m."""
    h = 0.5 * np.asarray(size, float)
    corners = np.array([[x, y, z] for x in (-1, 1) for y in (-1, 1) for z in (-1, 1)], float) * h
    # Index = 4*ix + 2*iy + iz; two triangles per face, outward.
    f = np.array([[0, 1, 3], [0, 3, 2], [4, 6, 7], [4, 7, 5], [0, 4, 5], [0, 5, 1],
                  [2, 3, 7], [2, 7, 6], [0, 2, 6], [0, 6, 4], [1, 5, 7], [1, 7, 3]], np.int64)
    return TriMesh(corners, f, name)


def tube(centreline: np.ndarray, radius: float | np.ndarray, segments: int = 16,
         name: str = "tube") -> TriMesh:
    """Closed tube (with flat end caps) of the given radius around a polyline.

    Args:
        centreline: (M, 3) points, M >= 2, m.
        radius: scalar or (M,) radius per point, m.
        segments: vertices per ring.
    Returns:
        Outward-wound mesh with M*segments + 2 vertices.
    """
    c = np.asarray(centreline, float)
    m = len(c)
    r = np.broadcast_to(np.asarray(radius, float), (m,))
    t, n, b = rotation_minimizing_frames(c)
    ang = 2.0 * np.pi * np.arange(segments) / segments
    ring = np.cos(ang)[None, :, None] * n[:, None, :] + np.sin(ang)[None, :, None] * b[:, None, :]
    verts = (c[:, None, :] + r[:, None, None] * ring).reshape(-1, 3)
    i = np.arange(m - 1)[:, None] * segments
    j = np.arange(segments)[None, :]
    jn = (j + 1) % segments
    a0, a1 = i + j, i + jn
    b0, b1 = a0 + segments, a1 + segments
    side = np.concatenate([np.stack([a0, a1, b1], -1).reshape(-1, 3),
                           np.stack([a0, b1, b0], -1).reshape(-1, 3)])
    start, end = m * segments, m * segments + 1
    jj = np.arange(segments)
    cap0 = np.stack([np.full(segments, start), (jj + 1) % segments, jj], 1)
    last = (m - 1) * segments
    cap1 = np.stack([np.full(segments, end), last + jj, last + (jj + 1) % segments], 1)
    verts = np.concatenate([verts, c[:1], c[-1:]])
    return TriMesh(verts, np.concatenate([side, cap0, cap1]), name)


def torus(major_radius: float, minor_radius: float, n_major: int = 48, n_minor: int = 12,
          name: str = "torus") -> TriMesh:
    """Torus around the z axis, centred on the origin."""
    u = 2.0 * np.pi * np.arange(n_major) / n_major
    v = 2.0 * np.pi * np.arange(n_minor) / n_minor
    uu, vv = np.meshgrid(u, v, indexing="ij")
    rr = major_radius + minor_radius * np.cos(vv)
    verts = np.stack([rr * np.cos(uu), rr * np.sin(uu), minor_radius * np.sin(vv)], -1).reshape(-1, 3)
    i = np.arange(n_major)[:, None]
    j = np.arange(n_minor)[None, :]
    a = i * n_minor + j
    b = ((i + 1) % n_major) * n_minor + j
    c = ((i + 1) % n_major) * n_minor + (j + 1) % n_minor
    d = i * n_minor + (j + 1) % n_minor
    faces = np.concatenate([np.stack([a, b, c], -1).reshape(-1, 3), np.stack([a, c, d], -1).reshape(-1, 3)])
    return TriMesh(verts, faces, name)


# ---------------------------------------------------------------------------------------------
# Smooth deformation.


class DisplacementField:
    """A smooth random vector field D(p) = sum_i a_i u_i sin(k_i . p + phi_i).

    The map p -> p + D(p) is injective (so it cannot make a closed surface intersect itself) when the
    Lipschitz constant of D, bounded by sum_i |a_i| |k_i|, is below 1; the constructor scales the
    amplitudes down to ``max_lipschitz`` if needed.

    Args:
        rng: numpy Generator.
        n_waves: number of sine components.
        amplitude: (max) amplitude per component, m.
        wavelength: (min, max) wavelength range, m.
        max_lipschitz: bound on the field's Lipschitz constant (< 1).
    """

    def __init__(self, rng: np.random.Generator, n_waves: int, amplitude: float,
                 wavelength: tuple[float, float], max_lipschitz: float = 0.6):
        k_dir = rng.normal(size=(n_waves, 3))
        k_dir /= np.linalg.norm(k_dir, axis=1, keepdims=True)
        lam = rng.uniform(wavelength[0], wavelength[1], n_waves)
        self.k = k_dir * (2.0 * np.pi / lam)[:, None]
        u = rng.normal(size=(n_waves, 3))
        self.u = u / np.linalg.norm(u, axis=1, keepdims=True)
        self.a = rng.uniform(0.5, 1.0, n_waves) * amplitude
        self.phi = rng.uniform(0.0, 2.0 * np.pi, n_waves)
        lip = float(np.sum(self.a * np.linalg.norm(self.k, axis=1)))
        if lip > max_lipschitz:
            self.a *= max_lipschitz / lip

    def __call__(self, p: np.ndarray) -> np.ndarray:
        s = np.sin(p @ self.k.T + self.phi)  # (N, n)
        return (s * self.a) @ self.u


# ---------------------------------------------------------------------------------------------
# Checks and ray casting.


def check_mesh(mesh: TriMesh, label: str, *, closed: bool = False, min_area: float = 1e-14) -> None:
    """Raise MeshError (naming ``label``) for an empty, non-finite or degenerate mesh.

    Args:
        closed: also require every edge to be shared by exactly two faces with opposite orientation
            (a closed, consistently wound surface) and a positive enclosed volume (outward normals).
        min_area: a triangle smaller than this (m^2) counts as degenerate.
    """
    v, f = mesh.vertices, mesh.faces
    if len(v) == 0 or len(f) == 0:
        raise MeshError(f"{label}: empty mesh ({len(v)} vertices, {len(f)} faces)")
    if not np.all(np.isfinite(v)):
        raise MeshError(f"{label}: mesh has NaN or infinite vertex coordinates")
    if f.min() < 0 or f.max() >= len(v):
        raise MeshError(f"{label}: face index out of range (0..{len(v) - 1})")
    used = np.zeros(len(v), bool)
    used[f.ravel()] = True
    extent = v[used].max(axis=0) - v[used].min(axis=0)
    if np.sort(extent)[1] < 1e-6:
        raise MeshError(f"{label}: degenerate mesh (extent {extent.round(6).tolist()} m)")
    areas = 0.5 * np.linalg.norm(mesh.face_normals, axis=1)
    n_bad = int(np.sum(areas < min_area))
    if closed and n_bad:
        raise MeshError(f"{label}: {n_bad} degenerate (zero-area) triangles")
    if n_bad == len(f):
        raise MeshError(f"{label}: degenerate mesh (all triangles have zero area)")
    if closed:
        a = f.ravel()
        b = f[:, [1, 2, 0]].ravel()
        n = np.int64(len(v))
        key = np.sort(a * n + b)
        if np.any(key[1:] == key[:-1]):
            raise MeshError(f"{label}: inconsistent winding (a directed edge is used twice)")
        # Every directed edge must have its reverse.
        if not np.array_equal(key, np.sort(b * n + a)):
            raise MeshError(f"{label}: mesh is not closed (boundary edges)")
        if mesh.volume <= 0.0:
            raise MeshError(f"{label}: normals point inwards (negative enclosed volume)")


def check_meshes(meshes: dict, reject) -> dict:
    """Rounds every mesh of ``{key: [TriMesh]}`` and checks it is closed; raises ``reject(message)``
    (the caller's retry exception) for the first bad one. Returns the rounded dict."""
    meshes = {k: [m.rounded() for m in ms] for k, ms in meshes.items()}
    for key, ms in meshes.items():
        for m in ms:
            try:
                check_mesh(m, f"{key}/{m.name}", closed=True)
            except ValueError as e:
                raise reject(str(e)) from None
    return meshes


def _plane_basis(d: np.ndarray) -> np.ndarray:
    d = np.asarray(d, float) / np.linalg.norm(d)
    if d[0] == 0.0 and d[1] == 0.0:
        return np.array([[1.0, 0.0, 0.0], [0.0, np.sign(d[2]), 0.0]])
    helper = np.array([1.0, 0.0, 0.0]) if abs(d[0]) < 0.9 else np.array([0.0, 1.0, 0.0])
    e1 = np.cross(d, helper)
    e1 /= np.linalg.norm(e1)
    return np.stack([e1, np.cross(d, e1)])  # (2, 3)


def ray_hits(origins: np.ndarray, direction: np.ndarray | None, mesh: TriMesh, *,
             towards: np.ndarray | None = None, t_min: float = 1e-9) -> np.ndarray:
    """Number of crossings of rays with a mesh (Moller-Trumbore on culled ray/face pairs).

    Either all rays share one ``direction`` (3,), or they all point at one point ``towards`` (3,)
    (then a crossing counts only between the origin and that point). Faces are culled by their
    bounding box in a projection along the rays (orthographic for a shared direction, central from
    ``towards`` otherwise), so the exact test runs on few pairs.

    Args:
        origins: (N, 3) ray origins.
        direction: (3,) shared direction, or None when ``towards`` is given.
        mesh: the mesh.
        towards: (3,) common target point of the rays.
        t_min: hits closer than this (in units of the ray's direction vector) are ignored.
    Returns:
        (N,) int count of faces crossed.
    """
    o = np.asarray(origins, float).reshape(-1, 3)
    v = mesh.vertices
    f = mesh.faces
    if len(o) == 0 or len(f) == 0:
        return np.zeros(len(o), np.int64)
    if towards is None:
        d_all = np.broadcast_to(np.asarray(direction, float), o.shape)
        basis = _plane_basis(d_all[0])
        o2 = o @ basis.T
        v2 = v @ basis.T
        t_max = np.inf
    else:
        c = np.asarray(towards, float)
        d_all = c - o
        axis = -d_all.mean(axis=0)  # from the common point back towards the origins
        axis /= np.linalg.norm(axis)
        basis = _plane_basis(axis)

        def project(x):
            rel = x - c
            depth = rel @ axis
            return (rel @ basis.T) / np.where(np.abs(depth) > 1e-12, depth, 1e-12)[:, None], depth

        o2, _ = project(o)
        v2, vdepth = project(v)
        t_max = 1.0
    tri2 = v2[f]  # (F, 3, 2)
    lo, hi = tri2.min(axis=1), tri2.max(axis=1)
    if towards is not None:
        # Faces (partly) behind the common point do not project faithfully: never cull them.
        behind = (vdepth[f] <= 1e-9).any(axis=1)
        lo[behind] = -np.inf
        hi[behind] = np.inf
    # Keep only faces overlapping the origins' bounding box, then test pairs.
    olo, ohi = o2.min(axis=0), o2.max(axis=0)
    keep = np.nonzero(np.all(hi >= olo, axis=1) & np.all(lo <= ohi, axis=1))[0]
    if len(keep) == 0:
        return np.zeros(len(o), np.int64)
    f, lo, hi = f[keep], lo[keep], hi[keep]
    inside = ((o2[:, None, 0] >= lo[None, :, 0]) & (o2[:, None, 0] <= hi[None, :, 0]) &
              (o2[:, None, 1] >= lo[None, :, 1]) & (o2[:, None, 1] <= hi[None, :, 1]))
    ri, fi = np.nonzero(inside)
    counts = np.zeros(len(o), np.int64)
    if len(ri) == 0:
        return counts
    dd = d_all[ri]
    v0 = v[f[fi, 0]]
    e1 = v[f[fi, 1]] - v0
    e2 = v[f[fi, 2]] - v0
    pvec = np.cross(dd, e2)
    det = np.einsum("nk,nk->n", pvec, e1)
    ok = np.abs(det) > 1e-20
    inv = np.where(ok, 1.0 / np.where(ok, det, 1.0), 0.0)
    tvec = o[ri] - v0
    uu = np.einsum("nk,nk->n", tvec, pvec) * inv
    qvec = np.cross(tvec, e1)
    vv = np.einsum("nk,nk->n", dd, qvec) * inv
    tt = np.einsum("nk,nk->n", e2, qvec) * inv
    hit = ok & (uu >= 0) & (vv >= 0) & (uu + vv <= 1) & (tt > t_min) & (tt < t_max)
    np.add.at(counts, ri[hit], 1)
    return counts


def points_inside(points: np.ndarray, mesh: TriMesh) -> np.ndarray:
    """(N,) bool: inside a closed mesh, by the parity of crossings along a slightly tilted ray."""
    return ray_hits(points, np.array([0.0123, 0.0311, 1.0]), mesh) % 2 == 1


def hidden_from(origins: np.ndarray, occluders: list[TriMesh], camera: np.ndarray | None) -> bool:
    """True when any origin's ray straight up (or, with a camera point, towards it) hits an occluder."""
    for m in occluders:
        if ray_hits(origins, np.array([0.0, 0.0, 1.0]), m).any():
            return True
        if camera is not None and ray_hits(origins, None, m, towards=camera).any():
            return True
    return False
