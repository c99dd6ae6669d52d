"""Drawing perception and planning results on a pydrake Meshcat (pure functions, no Drake systems).

Everything is drawn in the world frame W, in metres. Each function owns the Meshcat subtree at the ``path``
it is given and replaces what was there, so calling it again with a new result updates the view. The
colours are the class palette of ``lapclip.systems.viz.common`` (also used by the MCAP log and figures).
Works headless: a Meshcat created without a browser records everything, and ``meshcat.StaticHtml()``
exports it.

Curves (splines, plan paths, the shaft) are tubes of triangles (:func:`draw_tube`), not Meshcat lines: browsers
draw WebGL lines one pixel wide whatever width is asked, which is too thin to see at the bench's scale.
"""

from __future__ import annotations

import numpy as np
from pydrake.geometry import Box, Cylinder, Meshcat, Rgba, Sphere
from pydrake.math import RigidTransform, RollPitchYaw
from pydrake.perception import BaseField, Fields, PointCloud

from lapclip.systems.types import VESSEL_TARGET_LABEL
from lapclip.systems.viz.common import CLASS_COLORS_RGB, class_colors, sample_curve


def _rgba(rgb, a: float = 1.0) -> Rgba:
    return Rgba(float(rgb[0]), float(rgb[1]), float(rgb[2]), a)


def draw_cloud(meshcat: Meshcat, path: str, points_W: np.ndarray, labels: np.ndarray | None = None,
               *, point_size: float = 0.002) -> None:
    """Draw a point cloud coloured by class.

    Args:
        points_W: (N, 3) metres, world frame (transform camera-frame points with X_WC first).
        labels: (N,) class ids (palette of viz.common); None draws every point grey (background colour).
        point_size: metres.
    Raises:
        ValueError: points not (N, 3), or labels of another length.
    """
    points_W = np.asarray(points_W, dtype=np.float32)
    if points_W.ndim != 2 or points_W.shape[1] != 3:
        raise ValueError(f"points_W must be (N, 3), got shape {points_W.shape}")
    n = len(points_W)
    if labels is None:
        labels = np.zeros(n, np.uint8)
    labels = np.asarray(labels).reshape(-1)
    if len(labels) != n:
        raise ValueError(f"{n} points but {len(labels)} labels")
    cloud = PointCloud(n, Fields(BaseField.kXYZs | BaseField.kRGBs))
    cloud.mutable_xyzs()[:] = points_W.T
    cloud.mutable_rgbs()[:] = np.round(255 * class_colors(labels)).astype(np.uint8).T
    meshcat.SetObject(path, cloud, point_size=point_size)


def tube_mesh(points: np.ndarray, radius: float, sides: int = 8) -> tuple[np.ndarray, np.ndarray]:
    """A closed-ended tube of ``radius`` (m) along a polyline: (vertices (3, V) float, faces (3, F) int).

    Args:
        points: (K, 3) polyline, K >= 2 (repeated points are dropped; fewer than 2 distinct ones give an
            empty mesh).
    """
    p = np.asarray(points, float).reshape(-1, 3)
    p = p[np.all(np.isfinite(p), axis=1)]
    if len(p):
        keep = np.r_[True, np.linalg.norm(np.diff(p, axis=0), axis=1) > 1e-9]
        p = p[keep]
    if len(p) < 2:
        return np.zeros((3, 0)), np.zeros((3, 0), int)
    t = np.gradient(p, axis=0)
    t /= np.linalg.norm(t, axis=1, keepdims=True)
    # A normal that turns smoothly along the curve: start from the axis least aligned with the first tangent.
    a = np.eye(3)[int(np.argmin(np.abs(t[0])))]
    n0 = np.cross(t[0], a)
    normals = np.empty_like(p)
    n = n0 / np.linalg.norm(n0)
    for k in range(len(p)):
        n = n - t[k] * float(n @ t[k])
        n /= max(np.linalg.norm(n), 1e-12)
        normals[k] = n
    binormals = np.cross(t, normals)
    ang = 2 * np.pi * np.arange(sides) / sides
    ring = (np.cos(ang)[None, :, None] * normals[:, None, :] + np.sin(ang)[None, :, None] * binormals[:, None, :])
    verts = (p[:, None, :] + radius * ring).reshape(-1, 3)
    K = len(p)
    faces = []
    for k in range(K - 1):
        for j in range(sides):
            a0, a1 = k * sides + j, k * sides + (j + 1) % sides
            b0, b1 = a0 + sides, a1 + sides
            faces += [(a0, a1, b0), (a1, b1, b0)]  # counter-clockwise seen from outside
    caps = np.array([p[0], p[-1]])
    c0, c1 = len(verts), len(verts) + 1
    for j in range(sides):
        faces += [(c0, (j + 1) % sides, j), (c1, (K - 1) * sides + j, (K - 1) * sides + (j + 1) % sides)]
    verts = np.vstack([verts, caps])
    return np.asfortranarray(verts.T), np.asfortranarray(np.array(faces, dtype=np.int32).T)


def draw_tube(meshcat: Meshcat, path: str, points: np.ndarray, *, radius: float = 0.001, rgba: Rgba | None = None,
              max_points: int = 200) -> None:
    """Draw a polyline (K, 3) in W as a tube of ``radius`` (m) at ``path`` (deleted when it has < 2 points).
    Long polylines are thinned to ``max_points`` evenly spaced samples (the first and last kept)."""
    p = np.asarray(points, float).reshape(-1, 3)
    p = p[np.all(np.isfinite(p), axis=1)]
    if len(p) > max_points:
        p = p[np.unique(np.linspace(0, len(p) - 1, max_points).round().astype(int))]
    vertices, faces = tube_mesh(p, radius)
    if faces.shape[1] == 0:
        meshcat.Delete(path)
        return
    meshcat.SetTriangleMesh(path, vertices, faces, rgba or Rgba(1.0, 1.0, 1.0, 1.0))


def draw_splines(meshcat: Meshcat, path: str, splines_W: dict, *, n: int = 100, radius: float = 0.0008) -> None:
    """Draw vessel splines as tubes of ``radius`` (m) at ``path/<vessel>``, in the vessel's target-class colour.

    Args:
        splines_W: vessel name -> spline in W (anything ``viz.common.sample_curve`` accepts: a VesselSpline,
            an object with sample(n)/points(n), or a (K, 3) array), or None for a vessel without a spline
            (its drawing is deleted).
        n: samples per spline.
    """
    for vessel, spline in splines_W.items():
        pts = sample_curve(spline, n)
        sub = f"{path}/{vessel}"
        if pts is None or len(pts) < 2 or not np.all(np.isfinite(pts)):
            meshcat.Delete(sub)
            continue
        rgb = CLASS_COLORS_RGB[VESSEL_TARGET_LABEL.get(vessel, 0)]
        draw_tube(meshcat, sub, pts, radius=radius, rgba=_rgba(rgb))


def draw_triad(meshcat: Meshcat, path: str, X_WF: RigidTransform, *, length: float = 0.015,
               radius: float = 0.0006, opacity: float = 1.0) -> None:
    """Draw the axes of frame F at X_WF: x red, y green, z blue cylinders of ``length`` (m)."""
    meshcat.SetTransform(path, X_WF)
    axes = {"x": (RollPitchYaw(0, np.pi / 2, 0), [length / 2, 0, 0], (1, 0, 0)),
            "y": (RollPitchYaw(np.pi / 2, 0, 0), [0, length / 2, 0], (0, 1, 0)),
            "z": (RollPitchYaw(0, 0, 0), [0, 0, length / 2], (0, 0, 1))}
    for name, (rpy, offset, rgb) in axes.items():
        meshcat.SetObject(f"{path}/{name}-axis", Cylinder(radius, length), _rgba(rgb, opacity))
        meshcat.SetTransform(f"{path}/{name}-axis", RigidTransform(rpy, offset))


def draw_targets(meshcat: Meshcat, path: str, targets: list, *, length: float = 0.015) -> None:
    """Draw clip targets (types.ClipTarget) at ``path/<vessel>/<index>``: a triad at X_WT and a 2 mm sphere
    at p_W. Targets not found are deleted from the view."""
    for target in targets:
        sub = f"{path}/{target.vessel}/{target.index}"
        p = np.asarray(target.p_W, dtype=float)
        if not target.found or not np.all(np.isfinite(p)):
            meshcat.Delete(sub)
            continue
        draw_triad(meshcat, f"{sub}/X_WT", target.X_WT, length=length)
        meshcat.SetObject(f"{sub}/point", Sphere(0.002), Rgba(1.0, 0.6, 0.0, 0.9))
        meshcat.SetTransform(f"{sub}/point", RigidTransform(p))


# Plan paths: verified (light green: apart from the targets' cyan and magenta), refused (orange-red).
PLAN_OK_RGB, PLAN_REFUSED_RGB = (0.55, 1.0, 0.35), (1.0, 0.35, 0.0)


def draw_plan(meshcat: Meshcat, path: str, plan, *, radius: float = 0.0012) -> None:
    """Draw a types.Plan: the tip path p_WT as a tube of ``radius`` (m; light green when verified ok,
    orange-red otherwise) at ``path/tip_path``, a sphere where it starts (``path/start``) and the target
    pose X_WT_target as a triad at ``path/X_WT_target`` (the argument order of the other drawing functions)."""
    pts = np.asarray(plan.p_WT, dtype=float).reshape(-1, 3)
    pts = pts[np.all(np.isfinite(pts), axis=1)]
    rgba = _rgba(PLAN_OK_RGB if plan.ok else PLAN_REFUSED_RGB)
    draw_tube(meshcat, f"{path}/tip_path", pts, radius=radius, rgba=rgba)
    if len(pts):
        meshcat.SetObject(f"{path}/start", Sphere(2.5 * radius), rgba)
        meshcat.SetTransform(f"{path}/start", RigidTransform(pts[0]))
    draw_triad(meshcat, f"{path}/X_WT_target", plan.X_WT_target, length=0.02)


def draw_current_target(meshcat: Meshcat, path: str, target) -> None:
    """The target the operator works on, unmistakable: a yellow sphere (6 mm) around it, a ring across the
    vessel in T's x-z plane and a 40 mm pin from above pointing at it; deleted for a target without a spline."""
    if target is None or not target.found or not np.all(np.isfinite(np.asarray(target.p_W, float))):
        meshcat.Delete(path)
        return
    p = np.asarray(target.p_W, float)
    yellow = Rgba(1.0, 0.92, 0.0, 1.0)
    meshcat.SetObject(f"{path}/halo", Sphere(0.006), Rgba(1.0, 0.92, 0.0, 0.35))
    meshcat.SetTransform(f"{path}/halo", RigidTransform(p))
    R = target.X_WT.rotation().matrix()
    ang = np.linspace(0, 2 * np.pi, 33)
    ring = p + 0.0075 * (np.cos(ang)[:, None] * R[:, 0] + np.sin(ang)[:, None] * R[:, 2])
    draw_tube(meshcat, f"{path}/ring", ring, radius=0.0007, rgba=yellow)
    draw_tube(meshcat, f"{path}/pin", np.array([p + [0, 0, 0.047], p + [0, 0, 0.008]]), radius=0.0012, rgba=yellow)


def draw_clip(meshcat: Meshcat, path: str, X_WT: RigidTransform, *, size=(0.009, 0.0015, 0.002)) -> None:
    """Draw a closed clip as a box at X_WT: ``size`` (m) along T's x (across the vessel), y, z."""
    meshcat.SetObject(path, Box(*size), Rgba(0.75, 0.75, 0.8, 1.0))
    meshcat.SetTransform(path, X_WT)


def draw_segmentation(meshcat: Meshcat, path: str, seg, *, point_size: float = 0.002) -> None:
    """Draw a types.Segmentation (points in C) in W, coloured by its predicted labels (seg.X_WC applied)."""
    points_C = np.asarray(seg.points, dtype=float).reshape(-1, 3)
    draw_cloud(meshcat, path, (seg.X_WC @ points_C.T).T if len(points_C) else points_C, seg.labels,
               point_size=point_size)


def draw_localization(meshcat: Meshcat, path: str, localization, *, n: int = 100) -> None:
    """Draw a types.Localization: world-frame splines at ``path/splines`` and targets at ``path/targets``."""
    draw_splines(meshcat, f"{path}/splines", localization.splines_W, n=n)
    draw_targets(meshcat, f"{path}/targets", localization.targets)


def show_during(meshcat: Meshcat, path: str, t_start_s: float, t_end_s: float | None = None) -> None:
    """In a Meshcat recording (``meshcat.StartRecording()``), make ``path`` visible only from ``t_start_s``
    until ``t_end_s`` (s of simulation time; None: to the end), e.g. one capture's cloud per path. Without a
    recording only the current visibility (shown) is set."""
    if t_start_s > 0:
        meshcat.SetProperty(path, "visible", False, 0.0)
    meshcat.SetProperty(path, "visible", True, t_start_s)
    if t_end_s is not None:
        meshcat.SetProperty(path, "visible", False, t_end_s)


def static_html_commands(html: str) -> list[bytes]:
    """The Meshcat commands embedded in ``meshcat.StaticHtml()`` (msgpack bytes, one per command), e.g. to
    check that a path was drawn: ``any(b"/lapclip/cloud" in c for c in static_html_commands(html))``."""
    import base64
    import re

    return [base64.b64decode(m) for m in re.findall(r'data:application/octet-binary;base64,([A-Za-z0-9+/=]+)', html)]
