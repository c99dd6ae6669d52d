"""Polylines, curves through point sets, and frames: the one home of lapclip's curve geometry.

Conventions (docs/architecture.md "Frames and units"): SI units, so every length and arc length is in
metres; a polyline is an (M, 3) float array of vertices in one frame, its arc length ``s`` runs from 0 at
the first vertex to its length at the last. Nothing here knows about vessels or phantoms: callers pass
their centrelines as arrays.

* Target regions (docs/architecture.md "Classes"): :data:`TARGET_LENGTH_M` (60 mm along the vessel) and
  :data:`TARGET_HALF_LENGTH_M` (30 mm either side of the target centre).
* Polylines: :func:`arc_lengths`, :func:`polyline_length`, :func:`point_at_arc_length`,
  :func:`arc_length_middle`, :func:`resample_polyline` (evenly spaced by count or spacing, optionally
  between two arc lengths), :func:`subdivide_polyline` (vertices kept, segments split),
  :func:`project_onto_polyline` (closest point: arc length and distance), :func:`min_curvature_radius`.
* Point sets and the curves through them: :func:`voxel_means` (one mean point per occupied voxel),
  :func:`gap_components` (points linked closer than a gap),
  :func:`order_along_curve` (arc length along the diameter path of a Euclidean minimum spanning tree),
  :func:`bin_nodes` (nodes as means of arc-length bins), :func:`extend_ends` (a node chain prolonged to
  its farthest points).
* Frames: :func:`rot_x`, :func:`rot_y`, :func:`rot_z` (rotation matrices about an axis),
  :func:`look_at_pose` (a camera pose X_WC in Drake's RgbdSensor convention) and
  :func:`rotation_minimizing_frames` (tangent and normals along a polyline by parallel transport).

Bad shapes raise ``ValueError`` naming the argument and the shape it had.
"""

from __future__ import annotations

import sys

import numpy as np
import scipy.sparse as sp
from scipy.sparse.csgraph import connected_components, dijkstra, minimum_spanning_tree
from scipy.spatial import cKDTree

# Length of a target region along its vessel, and half of it (docs/architecture.md "Classes"), m.
TARGET_LENGTH_M = 0.060
TARGET_HALF_LENGTH_M = 0.5 * TARGET_LENGTH_M

# Point-segment pairs per chunk of a projection (bounds its temporary arrays to ~12 MB each).
_PAIRS_PER_CHUNK = 500_000


# ---------------------------------------------------------------------------------------------------------
# Polylines.


# Up to this many points the graph steps run in the native kernels where built (brute-force k-NN there), up
# to this many point-segment pairs the projection onto a polyline.
_NATIVE_MAX_POINTS = 600
_NATIVE_MAX_PAIRS = 1 << 20


def _native(*arrays: np.ndarray):
    """The native kernels (systems/native/geometry_kernels.cpp) for small sets of finite points, or None (the
    numpy and scipy path computes the same). Only in a process that has loaded torch already (perception: the
    kernels link against it): a few milliseconds are not worth torch's import anywhere else."""
    if "torch" not in sys.modules or not all(len(a) and np.all(np.abs(a) < 1e6) for a in arrays):  # (NaN: no)
        return None
    from lapclip.systems.native import kernels

    return kernels()


def as_polyline(polyline, min_vertices: int = 1, name: str = "polyline") -> np.ndarray:
    """The polyline as an (M, 3) float64 array.

    Raises:
        ValueError: not (M, 3), or fewer than ``min_vertices`` vertices.
    """
    line = np.asarray(polyline, dtype=np.float64)
    if line.ndim != 2 or line.shape[1] != 3 or len(line) < min_vertices:
        raise ValueError(f"{name} must be an (M, 3) array with M >= {min_vertices}, got shape {line.shape}")
    return line


def _as_points(points, name: str = "points") -> np.ndarray:
    """(N, 3) float64 points from (N, 3) or a single (3,) point."""
    p = np.asarray(points, dtype=np.float64)
    if p.ndim not in (1, 2) or p.shape[-1] != 3:
        raise ValueError(f"{name} must be an (N, 3) array or one (3,) point, got shape {p.shape}")
    return p.reshape(-1, 3)


def arc_lengths(polyline) -> np.ndarray:
    """(M,) cumulative arc length of each vertex of a polyline (M, 3), m; 0 at the first vertex."""
    line = as_polyline(polyline)
    return np.concatenate([[0.0], np.cumsum(np.linalg.norm(np.diff(line, axis=0), axis=1))])


def polyline_length(polyline) -> float:
    """Total length of a polyline (M, 3), m (the sum of its segment lengths)."""
    line = as_polyline(polyline)
    return float(np.sum(np.linalg.norm(np.diff(line, axis=0), axis=1)))


def _interpolate(line: np.ndarray, s_vertices: np.ndarray, s: np.ndarray) -> np.ndarray:
    """(K, 3) points at arc lengths s (K,), linear between vertices, clamped to the ends."""
    return np.stack([np.interp(s, s_vertices, line[:, k]) for k in range(3)], axis=1)


def point_at_arc_length(polyline, s):
    """The point(s) of a polyline (M, 3) at arc length(s) ``s`` (m), linear between vertices.

    Arc lengths outside [0, length] give the end vertices.

    Returns:
        (3,) for a scalar ``s``, else (K, 3).
    """
    line = as_polyline(polyline)
    out = _interpolate(line, arc_lengths(line), np.atleast_1d(np.asarray(s, dtype=np.float64)))
    return out[0] if np.ndim(s) == 0 else out


def arc_length_middle(polyline) -> np.ndarray:
    """(3,) the point halfway along a polyline (M, 3) by arc length, m."""
    line = as_polyline(polyline)
    return point_at_arc_length(line, 0.5 * arc_lengths(line)[-1])


def resample_polyline(polyline, n: int | None = None, *, spacing: float | None = None, min_points: int = 2,
                      start: float | None = None, stop: float | None = None) -> np.ndarray:
    """Points evenly spaced in arc length along a polyline (M, 3), linear between its vertices.

    Args:
        polyline: (M, 3), m.
        n: how many points; or
        spacing: about this arc length between them, m (``ceil(span / spacing) + 1`` points, at least
            ``min_points``).
        start, stop: the arc-length span to cover, m, clamped to [0, length]; default the whole polyline.

    Returns:
        (n, 3) float64, from ``start`` to ``stop`` inclusive.
    Raises:
        ValueError: neither or both of n and spacing, n < 1 or spacing <= 0, or a bad polyline shape.
    """
    line = as_polyline(polyline)
    if (n is None) == (spacing is None):
        raise ValueError("resample_polyline takes either n or spacing")
    s = arc_lengths(line)
    s0 = 0.0 if start is None else max(0.0, start)
    s1 = s[-1] if stop is None else min(s[-1], stop)
    if spacing is not None:
        if not spacing > 0:
            raise ValueError(f"spacing must be > 0 m, got {spacing}")
        n = max(int(np.ceil((s1 - s0) / spacing)) + 1, min_points)
    if n < 1:
        raise ValueError(f"n must be >= 1, got {n}")
    return _interpolate(line, s, np.linspace(s0, s1, n))


def subdivide_polyline(polyline, max_step: float) -> np.ndarray:
    """The polyline with every segment split into equal pieces no longer than ``max_step`` (m).

    The vertices are kept (unlike :func:`resample_polyline`), so the result traces the same curve; a
    nearest-vertex distance to it is a point-to-curve distance to within ``max_step / 2``.

    Returns:
        (K, 3) float64, K >= M.
    """
    line = as_polyline(polyline)
    if not max_step > 0:
        raise ValueError(f"max_step must be > 0 m, got {max_step}")
    a, d = line[:-1], np.diff(line, axis=0)
    pieces = np.maximum(1, np.ceil(np.linalg.norm(d, axis=1) / max_step).astype(np.int64))
    seg = np.repeat(np.arange(len(d)), pieces)
    k = np.arange(len(seg)) - np.repeat(np.cumsum(pieces) - pieces, pieces) + 1   # 1 .. pieces per segment
    frac = (k / pieces[seg])[:, None]
    return np.vstack([line[:1], a[seg] + d[seg] * frac])


def project_onto_polyline(points, polyline, *, samples: int | None = None) -> tuple[np.ndarray, np.ndarray]:
    """Closest point of a polyline to each point: its arc length and the distance to it.

    Args:
        points: (N, 3) or one (3,) point, m, in the polyline's frame.
        polyline: (M, 3), M >= 2, m; zero-length segments are allowed.
        samples: None for the exact closest point on the segments. Given, the closest of ``samples``
            points evenly spaced in arc length along the polyline instead (arc lengths quantised to
            length / (samples - 1)); the centreline metrics' reference convention
            (lapclip.systems.localizer.metrics, docs/architecture.md "Metrics").

    Returns:
        s: (N,) arc length of each closest point, m, in [0, length].
        d: (N,) distance from each point to it, m.
    Raises:
        ValueError: bad shapes, or samples < 2.
    """
    p = _as_points(points)
    line = as_polyline(polyline, 2)
    s_vertices = arc_lengths(line)
    if samples is not None:
        if samples < 2:
            raise ValueError(f"samples must be >= 2, got {samples}")
        dense = resample_polyline(line, int(samples))
        s_dense = np.linspace(0.0, s_vertices[-1], len(dense))
        s_out, d2_out = np.zeros(len(p)), np.zeros(len(p))
        chunk = max(1, _PAIRS_PER_CHUNK // len(dense))
        for i in range(0, len(p), chunk):
            d2 = np.sum((p[i:i + chunk, None, :] - dense[None]) ** 2, axis=2)
            j = np.argmin(d2, axis=1)
            s_out[i:i + chunk] = s_dense[j]
            d2_out[i:i + chunk] = d2[np.arange(len(j)), j]
        return s_out, np.sqrt(d2_out)
    native = _native(p, line) if len(p) * len(line) <= _NATIVE_MAX_PAIRS else None
    found = None if native is None else native.project_polyline(  # one loop in C++ (~10x faster on a vessel's
        np.ascontiguousarray(p, np.float64), np.ascontiguousarray(line, np.float64), s_vertices)  # points)
    if found is not None:  # (None: a point as near two places of the line, where rounding decides: numpy's)
        return found
    a = line[:-1]
    ab = line[1:] - a
    len2 = np.maximum(np.einsum("ij,ij->i", ab, ab), 1e-300)
    s_out, d2_out = np.zeros(len(p)), np.zeros(len(p))
    chunk = max(1, _PAIRS_PER_CHUNK // len(a))
    for i in range(0, len(p), chunk):
        pp = p[i:i + chunk, None, :]
        t = np.clip(np.einsum("nmk,mk->nm", pp - a[None], ab) / len2[None], 0.0, 1.0)   # (n, M-1)
        d2 = np.sum((pp - (a[None] + t[..., None] * ab[None])) ** 2, axis=-1)
        j = np.argmin(d2, axis=1)
        rows = np.arange(len(j))
        d2_out[i:i + chunk] = d2[rows, j]
        s_out[i:i + chunk] = s_vertices[j] + t[rows, j] * np.sqrt(len2[j])
    return s_out, np.sqrt(d2_out)


def min_curvature_radius(polyline) -> float:
    """Smallest discrete curvature radius of a polyline (M, 3), m (inf when straight or M < 3).

    At each inner vertex: the mean of its two segment lengths over the turning angle there.
    """
    d = np.diff(as_polyline(polyline), axis=0)
    ds = np.linalg.norm(d, axis=1)
    t = d / ds[:, None]
    ang = np.arccos(np.clip(np.einsum("ij,ij->i", t[:-1], t[1:]), -1.0, 1.0))
    with np.errstate(divide="ignore"):
        radius = 0.5 * (ds[:-1] + ds[1:]) / ang
    return float(np.min(radius)) if len(radius) else np.inf


# ---------------------------------------------------------------------------------------------------------
# Point sets and the curves through them.


def voxel_means(points, size: float) -> np.ndarray:
    """The mean of the points (N, 3) in each occupied voxel of a grid of ``size`` (m) cubes anchored at
    integer multiples of size.

    Returns:
        (V, 3) float64, the voxels in lexicographic order of their integer grid coordinates.
    """
    P = _as_points(points)
    if not size > 0:
        raise ValueError(f"size must be > 0 m, got {size}")
    key = np.floor(P / size).astype(np.int64)
    _, inv = np.unique(key, axis=0, return_inverse=True)
    inv = inv.ravel()
    counts = np.bincount(inv)
    return np.stack([np.bincount(inv, weights=P[:, k]) for k in range(3)], axis=1) / counts[:, None]


def gap_components(points, gap_m: float) -> tuple[int, np.ndarray]:
    """Connected components of points (N, 3) linked closer than ``gap_m`` (m): (count, (N,) labels), labelled
    in the order of each component's first point."""
    P = _as_points(points)
    native = _native(P) if 1e-9 <= gap_m and len(P) <= _NATIVE_MAX_POINTS else None  # (cells of the gap)
    if native is not None:
        return native.gap_labels(np.ascontiguousarray(P, np.float64), float(gap_m))
    pairs = cKDTree(P).query_pairs(gap_m, output_type="ndarray")
    G = sp.coo_matrix((np.ones(len(pairs)), (pairs[:, 0], pairs[:, 1])), shape=(len(P), len(P)))
    return connected_components(G, directed=False)


def order_along_curve(points) -> tuple[np.ndarray, float]:
    """Arc-length coordinate of each of a set of points along the curve they lie on.

    The curve is the diameter path of the points' Euclidean minimum spanning tree (from the 10-NN graph
    when that is connected, else from all pairs), smoothed by a 3-point moving average that keeps its
    ends when it has 5 vertices or more; each point gets the arc length of its projection onto it.

    Args:
        points: (N, 3), N >= 2, m (thin, curve-like sets such as contracted skeleton points).
    Returns:
        (s (N,) m from one end of the path (direction arbitrary), the path's length m).
    Raises:
        RuntimeError: the spanning tree is not connected.

    Up to ``_NATIVE_MAX_POINTS`` points the path comes from the native kernels where built (the same tree and
    path; scipy's graph set-up was ~90 % of the time on a vessel's ~100 points).
    """
    Q = _as_points(points)
    n = len(Q)
    native = _native(Q) if 2 <= n <= _NATIVE_MAX_POINTS else None
    path = None if native is None else native.curve_path(np.ascontiguousarray(Q, np.float64), 10)  # (None: a tie)
    V = _tree_path(Q) if path is None else Q[path]
    if len(V) >= 5:  # smooth the zig-zag of the tree path, keep its ends
        Vs = V.copy()
        Vs[1:-1] = (V[:-2] + V[1:-1] + V[2:]) / 3.0
        V = Vs
    if len(V) < 2:
        return np.zeros(n), 0.0
    s, _ = project_onto_polyline(Q, V)
    return s, polyline_length(V)


def _tree_path(Q: np.ndarray) -> np.ndarray:
    """order_along_curve's path (scipy): the vertices of the spanning tree's diameter path, from end to end."""
    n = len(Q)
    # 1e-12 keeps coincident points linked (a zero weight would mean "no edge").
    k = min(10, n - 1)
    dist, idx = cKDTree(Q).query(Q, k=k + 1)
    G = sp.coo_matrix((dist[:, 1:].ravel() + 1e-12, (np.repeat(np.arange(n), k), idx[:, 1:].ravel())),
                      shape=(n, n)).tocsr()
    if connected_components(G, directed=False)[0] == 1:
        T = minimum_spanning_tree(G)
    else:
        D = np.linalg.norm(Q[:, None, :] - Q[None, :, :], axis=2) + 1e-12
        np.fill_diagonal(D, 0.0)
        T = minimum_spanning_tree(D)
    T = T + T.T
    d0 = dijkstra(T, indices=0)
    a = int(np.argmax(d0))
    da, pred = dijkstra(T, indices=a, return_predecessors=True)
    b = int(np.argmax(da))
    path = [b]
    while path[-1] != a:
        if pred[path[-1]] < 0:
            raise RuntimeError("minimum spanning tree is not connected")
        path.append(int(pred[path[-1]]))
    return Q[path[::-1]]


def bin_nodes(points, s: np.ndarray, spacing: float) -> np.ndarray:
    """Nodes along a curve: the means of the points (N, 3) in consecutive bins of their arc length s (N,).

    The bin count is ``round(span / spacing)`` (at least 4, so a cubic fits), the bins are of equal width
    over the span of ``s`` (m); empty bins are skipped.

    Returns:
        (K, 3) nodes ordered by increasing s.
    """
    P = _as_points(points)
    lo, hi = float(s.min()), float(s.max())
    n_bins = max(4, int(round((hi - lo) / spacing)))
    b = np.minimum(((s - lo) / max(hi - lo, 1e-12) * n_bins).astype(int), n_bins - 1)
    counts = np.bincount(b, minlength=n_bins)
    sums = np.stack([np.bincount(b, weights=P[:, i], minlength=n_bins) for i in range(3)], axis=1)
    nz = counts > 0
    return sums[nz] / counts[nz, None]


def extend_ends(nodes, points, s: np.ndarray, spacing: float) -> np.ndarray:
    """A node chain (M, 3) prolonged straight along its end directions up to the farthest projection of
    the points (N, 3) there (undoes the shortening of a contraction or of binning).

    Only points in the first / last quarter of their arc length ``s`` (N,) (m, from 0) count for each end,
    and an end moves only when the points reach more than a quarter ``spacing`` (m) beyond it. Chains of
    fewer than 3 nodes are returned unchanged.
    """
    nodes = as_polyline(nodes, name="nodes")
    P = _as_points(points)
    if len(nodes) < 3:
        return nodes
    L = float(s.max())
    out = [nodes]
    for end in (0, 1):
        chain = nodes if end == 0 else nodes[::-1]
        t = chain[0] - chain[2]
        t /= max(np.linalg.norm(t), 1e-12)
        near = P[s <= 0.25 * L] if end == 0 else P[s >= 0.75 * L]
        e = float(np.max((near - chain[0]) @ t)) if len(near) else 0.0
        if e > 0.25 * spacing:
            new = chain[0] + e * t
            out = [new[None], *out] if end == 0 else [*out, new[None]]
    return np.concatenate(out, axis=0)


# ---------------------------------------------------------------------------------------------------------
# Frames.


def rot_x(a: float) -> np.ndarray:
    """(3, 3) rotation about x by ``a`` rad."""
    c, s = np.cos(a), np.sin(a)
    return np.array([[1.0, 0.0, 0.0], [0.0, c, -s], [0.0, s, c]])


def rot_y(a: float) -> np.ndarray:
    """(3, 3) rotation about y by ``a`` rad."""
    c, s = np.cos(a), np.sin(a)
    return np.array([[c, 0.0, s], [0.0, 1.0, 0.0], [-s, 0.0, c]])


def rot_z(a: float) -> np.ndarray:
    """(3, 3) rotation about z by ``a`` rad."""
    c, s = np.cos(a), np.sin(a)
    return np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])


def look_at_pose(p_WC, p_Wtarget, up_W=(0.0, 0.0, 1.0)):
    """Pose X_WC (a RigidTransform) of a camera at ``p_WC`` (m) looking at ``p_Wtarget`` with W's ``up_W`` up
    in the image.

    C follows Drake's RgbdSensor convention (docs/architecture.md "Frames and units"): +z forward (towards
    the target), +x right, +y down. Looking along ``up_W``, any right direction is taken.

    Raises:
        ValueError: the camera position and the look-at point coincide.
    """
    from pydrake.math import RigidTransform, RotationMatrix

    p_WC = np.asarray(p_WC, float).reshape(3)
    z = np.asarray(p_Wtarget, float).reshape(3) - p_WC
    n = np.linalg.norm(z)
    if n < 1e-9:
        raise ValueError("camera position and look-at point coincide")
    z /= n
    up = np.asarray(up_W, float)
    x = np.cross(z, up)
    if np.linalg.norm(x) < 1e-6:  # looking along up: pick any right direction
        x = np.cross(z, [1.0, 0.0, 0.0] if abs(z[0]) < 0.9 else [0.0, 1.0, 0.0])
    x /= np.linalg.norm(x)
    y = np.cross(z, x)
    return RigidTransform(RotationMatrix(np.column_stack([x, y, z])), p_WC)


def rotation_minimizing_frames(polyline) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Tangents and two normals along a polyline by parallel transport (the double reflection method).

    Args:
        polyline: (M, 3), M >= 2, m, without zero-length segments.
    Returns:
        T, N, B: each (M, 3) unit vectors, T along the curve, (T, N, B) right-handed at every vertex.
    """
    p = as_polyline(polyline, 2)
    d = np.diff(p, axis=0)
    t = np.empty_like(p)
    t[0] = d[0]
    t[-1] = d[-1]
    t[1:-1] = d[:-1] / np.linalg.norm(d[:-1], axis=1, keepdims=True) + \
        d[1:] / np.linalg.norm(d[1:], axis=1, keepdims=True)
    t /= np.linalg.norm(t, axis=1, keepdims=True)
    helper = np.array([0.0, 0.0, 1.0]) if abs(t[0, 2]) < 0.9 else np.array([1.0, 0.0, 0.0])
    n = np.empty_like(p)
    n0 = np.cross(t[0], helper)
    n[0] = n0 / np.linalg.norm(n0)
    for i in range(len(p) - 1):
        v1 = p[i + 1] - p[i]
        c1 = v1 @ v1
        rL = n[i] - (2.0 / c1) * (v1 @ n[i]) * v1
        tL = t[i] - (2.0 / c1) * (v1 @ t[i]) * v1
        v2 = t[i + 1] - tL
        c2 = v2 @ v2
        ni = rL - (2.0 / c2) * (v2 @ rL) * v2 if c2 > 1e-30 else rL
        n[i + 1] = ni / np.linalg.norm(ni)
    b = np.cross(t, n)
    return t, n, b
