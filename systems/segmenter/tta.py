"""Test-time views: fixed rotations of a cloud about its centroid (SegmenterConfig.tta).

The segmenter averages its probabilities over the cloud and ``tta - 1`` rotated copies of it; the
rotations are drawn from a fixed seed, so inference stays deterministic. The random rotations of
training (``training/augment.py``) use the same helpers.
"""

from __future__ import annotations

import numpy as np

from lapclip.systems.geometry import rot_x, rot_y, rot_z


def rotation_matrix(axis: int, angle_rad: float) -> np.ndarray:
    """(3, 3) rotation by ``angle_rad`` about x (axis 0), y (1) or z (any other)."""
    return (rot_x if axis == 0 else rot_y if axis == 1 else rot_z)(angle_rad)


def about_centroid(points, M):
    points = np.asarray(points, np.float64)
    c = points.mean(0)
    return ((points - c) @ np.asarray(M).T + c)


def random_rotation(rng: np.random.Generator, max_deg: float) -> np.ndarray:
    """R = Rz Ry Rx with each angle U[-max_deg, max_deg] degrees."""
    R = np.eye(3)
    for axis in range(3):
        R = rotation_matrix(axis, np.deg2rad(rng.uniform(-max_deg, max_deg))) @ R
    return R


def test_time_copies(points, copies: int, max_deg: float, seed: int = 0) -> np.ndarray:
    """(copies, N, 3) float32: the cloud itself, then copies - 1 fixed rotations of it about its centroid
    (random_rotation with ``seed``: the same rotations every call, so inference stays deterministic).
    Test-time augmentation: a network's probabilities averaged over these views (SegmenterConfig.tta)."""
    if copies < 1:
        raise ValueError(f"test-time copies must be >= 1, got {copies}")
    rng = np.random.default_rng(seed)
    views = [np.eye(3)] + [random_rotation(rng, max_deg) for _ in range(copies - 1)]
    return np.stack([about_centroid(points, R) for R in views]).astype(np.float32)
