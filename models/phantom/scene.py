"""Register a Phantom's geometry with a SceneGraph (anchored, its own source).

Each phantom mesh becomes one anchored OBJ Mesh with illustration (a colour per class) and perception
properties; its perception label is ``RenderLabel(CLASS_RENDER_LABEL_OFFSET + class id)`` with the
class from the mesh key (liver/other -> 0, gallbladder -> 3, fat -> 4, cystic_duct -> 5,
cystic_artery -> 6). The target classes 1/2 are not rendered: the camera code assigns them per point by
arc length along the centreline (Phantom.in_target_region).

Proximity: Drake treats a Mesh's proximity geometry as its convex hull, which would fill Calot's
triangle, so proximity goes on primitive approximations only: capsule chains along the vessels, one
ellipsoid (principal axes of the vertices) per liver, gallbladder and fat mesh, and per connected
part of the ``other`` meshes an oriented box (grasper rod and jaws, clip legs) or, for a part that
fills its box poorly (the RCM ring), small spheres along it, which leaves the ring's hole free.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
from pydrake.common import MemoryFile
from pydrake.geometry import (
    Box,
    Capsule,
    Ellipsoid,
    GeometryInstance,
    IllustrationProperties,
    InMemoryMesh,
    Mesh,
    PerceptionProperties,
    ProximityProperties,
    RenderLabel,
    Rgba,
    SceneGraph,
    Sphere,
)
from pydrake.math import RigidTransform, RotationMatrix

from lapclip.models.phantom.mesh import TriMesh
from lapclip.models.phantom.mesh_io import obj_text
from lapclip.models.phantom.parts import clip_mesh  # noqa: F401  (re-exported: the scene is where users look for it)
from lapclip.models.phantom.phantom import MESH_KEY_CLASS, MESH_KEYS, Phantom
from lapclip.systems.geometry import arc_lengths
from lapclip.systems.types import BACKGROUND, CLASS_RENDER_LABEL_OFFSET

# Display colours (RGBA) per mesh key.
MESH_KEY_COLOUR = {
    "liver": (0.50, 0.14, 0.12, 1.0),
    "gallbladder": (0.42, 0.58, 0.30, 1.0),
    "fat": (0.95, 0.85, 0.50, 1.0),
    "cystic_duct": (0.88, 0.86, 0.74, 1.0),
    "cystic_artery": (0.80, 0.22, 0.22, 1.0),
    "other": (0.62, 0.63, 0.66, 1.0),
}
TABLE_COLOUR = (0.35, 0.36, 0.38, 1.0)
# Capsules along a vessel span this many centreline samples each.
CAPSULE_STRIDE = 3


def class_render_label(class_id: int) -> RenderLabel:
    """The perception label of geometry of class ``class_id``."""
    return RenderLabel(CLASS_RENDER_LABEL_OFFSET + int(class_id))


def _mesh_shape(mesh: TriMesh, mesh_dir: Path | None) -> Mesh:
    if mesh_dir is not None:
        path = Path(mesh_dir) / f"{mesh.name}.obj"
    else:
        path = mesh.source
    if path is not None and path.suffix.lower() == ".obj" and path.is_file():
        return Mesh(str(path.resolve()))
    contents = MemoryFile(obj_text(mesh), ".obj", f"{mesh.name}.obj")
    return Mesh(InMemoryMesh(mesh_file=contents))


def _pose(R: np.ndarray, p: np.ndarray) -> RigidTransform:
    return RigidTransform(RotationMatrix(np.asarray(R, float)), np.asarray(p, float))


def _frame_z(axis: np.ndarray) -> np.ndarray:
    """A rotation whose z column is ``axis``."""
    z = axis / np.linalg.norm(axis)
    helper = np.array([1.0, 0.0, 0.0]) if abs(z[0]) < 0.9 else np.array([0.0, 1.0, 0.0])
    x = np.cross(helper, z)
    x /= np.linalg.norm(x)
    return np.stack([x, np.cross(z, x), z], axis=1)


def vessel_capsules(centreline: np.ndarray, radius: float, stride: int = CAPSULE_STRIDE) -> list[tuple]:
    """Capsules (shape, R_PG, p_PG) covering a vessel: one per ``stride`` centreline segments."""
    idx = list(range(0, len(centreline) - 1, stride)) + [len(centreline) - 1]
    out = []
    for a, b in zip(idx[:-1], idx[1:]):
        pa, pb = centreline[a], centreline[b]
        d = pb - pa
        length = float(np.linalg.norm(d))
        if length < 1e-9:
            continue
        out.append((Capsule(radius, length), _frame_z(d), 0.5 * (pa + pb)))
    return out


def _principal_frame(vertices: np.ndarray):
    """(centre, R (right-handed principal axes as columns), lo, hi extents along them) of points."""
    centre = vertices.mean(axis=0)
    _, _, vt = np.linalg.svd(vertices - centre, full_matrices=False)
    R = vt.T
    if np.linalg.det(R) < 0:
        R[:, 2] *= -1.0
    local = (vertices - centre) @ R
    return centre, R, local.min(axis=0), local.max(axis=0)


def ellipsoid_fit(vertices: np.ndarray) -> tuple:
    """An ellipsoid (shape, R_PG, p_PG) along the principal axes, spanning the vertices' extent."""
    centre, R, lo, hi = _principal_frame(vertices)
    semi = np.maximum(0.5 * (hi - lo), 1e-4)
    return Ellipsoid(*semi), R, centre + R @ (0.5 * (hi + lo))


# Vessel points nearer the gallbladder neck than this (m, along the vessel) may lie inside the
# gallbladder's and liver's proximity ellipsoids (the vessels start inside the neck).
VESSEL_START_SKIP = 0.015
# Clearance kept between a shrunk ellipsoid and the vessels' surface, m.
VESSEL_CLEARANCE = 0.001


def _clear_of_vessels(ellipsoid: tuple, phantom: Phantom) -> tuple:
    """Shrink an ellipsoid (shape, R, p) about its centre until the vessels (beyond the first
    VESSEL_START_SKIP) lie outside it by their radius + VESSEL_CLEARANCE, so clearance queries near
    the vessels see the vessels, not a hull over them."""
    shape, R, p = ellipsoid
    semi = np.array([shape.a(), shape.b(), shape.c()])
    scale = 1.0
    for v in phantom.vessels.values():
        s = arc_lengths(v.centreline)
        pts = v.centreline[s > VESSEL_START_SKIP]
        if len(pts) == 0:
            continue
        local = (pts - p) @ R
        rho = np.linalg.norm(local / semi, axis=1)  # < 1: inside
        dist = np.linalg.norm(local, axis=1)
        # Shrinking by scale moves the surface point along each ray to scale * |local| / rho.
        need = rho * np.maximum(dist - v.radius - VESSEL_CLEARANCE, 0.0) / np.maximum(dist, 1e-12)
        scale = min(scale, float(np.min(need)))
    scale = max(scale, 0.05)
    return Ellipsoid(*(semi * scale)), R, p


def _components(mesh: TriMesh) -> list[np.ndarray]:
    """Vertex index arrays of the connected components (vertices linked by faces)."""
    from scipy.sparse import coo_matrix
    from scipy.sparse.csgraph import connected_components

    f = mesh.faces
    n = len(mesh.vertices)
    rows, cols = np.r_[f[:, 0], f[:, 1]], np.r_[f[:, 1], f[:, 2]]
    graph = coo_matrix((np.ones(len(rows)), (rows, cols)), shape=(n, n))
    _, labels = connected_components(graph, directed=False)
    used = np.unique(f)
    return [used[labels[used] == r] for r in np.unique(labels[used])]


def part_primitives(mesh: TriMesh) -> list[tuple]:
    """Primitives (shape, R, p) for each connected part of a mesh: an oriented box along the part's
    principal axes when the part fills at least 40 % of that box (rods, jaws, clip legs), else spheres
    along it, one per angular sector about its centre about as long as the part is thick, which keeps
    a hole free (the RCM ring)."""
    out = []
    for comp in _components(mesh):
        v = mesh.vertices[comp]
        centre, R, lo, hi = _principal_frame(v)
        size = np.maximum(hi - lo, 1e-4)
        faces = mesh.faces[np.isin(mesh.faces[:, 0], comp)]
        volume = abs(TriMesh(mesh.vertices, faces).volume)
        if volume >= 0.4 * float(np.prod(size)):
            out.append((Box(*size), R, centre + R @ (0.5 * (hi + lo))))
            continue
        # Spheres along the part: bins of angle about its centre in its principal plane, each about
        # as long as the part is thick (a ring becomes a necklace of spheres).
        local = (v - centre) @ R
        angle = np.arctan2(local[:, 1], local[:, 0])
        radius_mean = float(np.mean(np.hypot(local[:, 0], local[:, 1])))
        n_bins = int(np.clip(np.ceil(2.0 * np.pi * radius_mean / max(size.min(), 0.003)), 4, 64))
        bins = np.minimum(((angle + np.pi) / (2.0 * np.pi) * n_bins).astype(np.int64), n_bins - 1)
        for k in np.unique(bins):
            pts = v[bins == k]
            c = pts.mean(axis=0)
            r = max(float(np.max(np.linalg.norm(pts - c, axis=1))), 5e-4)
            out.append((Sphere(r), np.eye(3), c))
    return out


def proximity_primitives(phantom: Phantom, key: str, mesh: TriMesh) -> list[tuple]:
    """The primitive approximations (shape, R_PG, p_PG) used for a phantom mesh's proximity role."""
    if key in phantom.vessels:
        v = phantom.vessels[key]
        return vessel_capsules(v.centreline, v.radius)
    if key in ("liver", "gallbladder"):
        return [_clear_of_vessels(ellipsoid_fit(mesh.vertices), phantom)]
    if key == "fat":
        return [ellipsoid_fit(mesh.vertices)]
    return part_primitives(mesh)


def AddPhantomGeometry(scene_graph: SceneGraph, phantom: Phantom, X_WP: RigidTransform, *,
                       source_name: str = "phantom", mesh_dir: Path | None = None, proximity: bool = True,
                       add_table: bool = False, table_size: tuple = (1.2, 1.2, 0.02)) -> dict[int, list]:
    """Register the phantom as anchored geometry of a new SceneGraph source.

    Args:
        scene_graph: a SceneGraph (not yet used in a built Diagram context).
        phantom: the Phantom (meshes in P).
        X_WP: pose of the phantom frame P in the world.
        source_name: name of the new geometry source (must be unused).
        mesh_dir: a directory holding ``<mesh name>.obj`` files. None: each mesh's own OBJ file
            (``TriMesh.source``, set by load_phantom/write_phantom). A mesh without such a file is
            passed to Drake in memory as OBJ text, so nothing has to be written to disk.
        proximity: also register the primitive approximations with a proximity role.
        add_table: also add the table top (a box whose top face is the plane z = 0 of P, class 0).
        table_size: the table box (x, y, z) size, m.
    Returns:
        class id -> list of GeometryId (perception/illustration meshes and proximity primitives).
    """
    source_id = scene_graph.RegisterSource(source_name)
    ids: dict[int, list] = {}
    taken: set[str] = set()
    for key in MESH_KEYS:
        cls = MESH_KEY_CLASS[key]
        for mesh in phantom.meshes.get(key, []):
            name, k = f"{source_name}/{key}/{mesh.name}", 1
            while name in taken:
                name, k = f"{source_name}/{key}/{mesh.name}#{k}", k + 1
            taken.add(name)
            inst = GeometryInstance(X_WP, _mesh_shape(mesh, mesh_dir), name)
            _add_visual_roles(inst, MESH_KEY_COLOUR[key], cls)
            ids.setdefault(cls, []).append(scene_graph.RegisterAnchoredGeometry(source_id, inst))
            if not proximity:
                continue
            for i, (shape, R, p) in enumerate(proximity_primitives(phantom, key, mesh)):
                pinst = GeometryInstance(X_WP @ _pose(R, p), shape, f"{name}/proximity_{i}")
                pinst.set_proximity_properties(ProximityProperties())
                ids[cls].append(scene_graph.RegisterAnchoredGeometry(source_id, pinst))
    if add_table:
        size = np.asarray(table_size, float)
        inst = GeometryInstance(X_WP @ RigidTransform([0.0, 0.0, -0.5 * size[2]]), Box(*size),
                                f"{source_name}/table")
        _add_visual_roles(inst, TABLE_COLOUR, BACKGROUND)
        if proximity:
            inst.set_proximity_properties(ProximityProperties())
        ids.setdefault(BACKGROUND, []).append(scene_graph.RegisterAnchoredGeometry(source_id, inst))
    return ids


def _add_visual_roles(inst: GeometryInstance, rgba: tuple, class_id: int) -> None:
    illus = IllustrationProperties()
    illus.AddProperty("phong", "diffuse", Rgba(*rgba))
    inst.set_illustration_properties(illus)
    perc = PerceptionProperties()
    perc.AddProperty("phong", "diffuse", Rgba(*rgba))
    perc.AddProperty("label", "id", class_render_label(class_id))
    inst.set_perception_properties(perc)
