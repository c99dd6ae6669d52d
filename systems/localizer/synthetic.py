"""Synthetic vessel regions for tests and benchmarks: the visible surface of a tube around a known curve.

A tube of radius r around a centreline c(s) is sampled densely on its surface; a surface point is kept
when it faces the camera (its outward normal has a positive component towards the camera centre) and,
optionally, when it is not below ``min_height`` (the liver behind). The kept points are voxelised
(voxel centroids, as the preprocessing does) and Gaussian noise is added. Deterministic per seed.
A camera at ``BENCH_CAMERA_W`` looking at ``BENCH_LOOK_AT_W`` is
``lapclip.systems.geometry.look_at_pose(BENCH_CAMERA_W, BENCH_LOOK_AT_W)``.
"""

from __future__ import annotations

from collections.abc import Callable

import numpy as np

from lapclip.systems.geometry import voxel_means


def _frames(centre: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Unit tangent and two normals (rotation-minimising by projection) along a dense polyline (K, 3)."""
    t = np.gradient(centre, axis=0)
    t /= np.linalg.norm(t, axis=1, keepdims=True)
    ref = np.array([0.0, 0.0, 1.0]) if abs(t[0, 2]) < 0.9 else np.array([1.0, 0.0, 0.0])
    n1 = np.cross(t, ref)
    n1 /= np.linalg.norm(n1, axis=1, keepdims=True)
    n2 = np.cross(t, n1)
    return n1, n2


def tube_surface(curve: Callable[[np.ndarray], np.ndarray], u_range: tuple[float, float], *,
                 radius: float, p_W_camera: np.ndarray, voxel: float = 0.003, noise_m: float = 0.0001,
                 density_m: float = 0.0003, seed: int = 0) -> tuple[np.ndarray, np.ndarray]:
    """Visible, voxelised, noisy surface points of a tube around ``curve``.

    Args:
        curve: maps (K,) parameters to (K, 3) centreline points, metres, frame W.
        u_range: parameter interval.
        radius: tube radius, metres.
        p_W_camera: (3,) camera centre in W.
        voxel: voxel edge for downsampling, metres (0 keeps all samples).
        noise_m: standard deviation of the isotropic Gaussian noise, metres.
        density_m: spacing of the dense surface samples, metres.
        seed: noise seed.
    Returns:
        (points (N, 3) in W, dense centreline (K, 3) in W).
    """
    u = np.linspace(*u_range, 4000)
    c = curve(u)
    seg = np.linalg.norm(np.diff(c, axis=0), axis=1)
    length = float(seg.sum())
    K = max(int(length / density_m), 10)
    s_tab = np.concatenate([[0.0], np.cumsum(seg)])
    uk = np.interp(np.linspace(0.0, length, K), s_tab, u)
    centre = curve(uk)
    n1, n2 = _frames(centre)
    n_ang = max(int(2 * np.pi * radius / density_m), 12)
    ang = np.linspace(0.0, 2 * np.pi, n_ang, endpoint=False)
    normal = np.cos(ang)[None, :, None] * n1[:, None, :] + np.sin(ang)[None, :, None] * n2[:, None, :]
    pts = centre[:, None, :] + radius * normal
    to_cam = np.asarray(p_W_camera, float)[None, None, :] - pts
    visible = np.einsum("kai,kai->ka", normal, to_cam) > 0.0
    pts = pts[visible]
    if voxel > 0:
        pts = voxel_means(pts, voxel)
    rng = np.random.default_rng(seed)
    pts = pts + rng.normal(0.0, noise_m, pts.shape)
    return pts, centre


def straight(p0, p1) -> Callable[[np.ndarray], np.ndarray]:
    """Straight segment from p0 (u = 0) to p1 (u = 1)."""
    p0, p1 = np.asarray(p0, float), np.asarray(p1, float)
    return lambda u: p0[None] + np.asarray(u)[:, None] * (p1 - p0)[None]


def circle_arc(centre, radius: float, z: float = 0.0) -> Callable[[np.ndarray], np.ndarray]:
    """Horizontal circle arc (parameter = angle, rad) around ``centre`` at height offset z."""
    centre = np.asarray(centre, float)
    return lambda a: centre[None] + np.stack([radius * np.cos(a), radius * np.sin(a),
                                              np.full_like(np.asarray(a, float), z)], axis=1)


def helix(centre, radius: float, pitch: float) -> Callable[[np.ndarray], np.ndarray]:
    """Helix around the x axis through ``centre``: x = pitch * a / (2 pi), (y, z) on a circle."""
    centre = np.asarray(centre, float)
    return lambda a: centre[None] + np.stack([pitch * a / (2 * np.pi), radius * np.cos(a),
                                              radius * np.sin(a)], axis=1)


# The bench camera of the Sim scenario (bench layout).
BENCH_CAMERA_W = np.array([1.50, 0.25, 0.95])
BENCH_LOOK_AT_W = np.array([0.60, 0.0, 0.04])
