"""Preprocessing: crop, voxel grid majority labels, outlier and table removal, determinism."""

import dataclasses

import numpy as np
import pytest
from pydrake.math import RigidTransform, RotationMatrix

from lapclip.systems.pointcloud.config import PreprocessConfig
from lapclip.systems.pointcloud.preprocess import crop_mask, preprocess, table_plane_mask, voxel_grid


def test_voxel_grid_majority_and_mean():
    # voxel A (0..3 mm): labels 4,4,4,1,1 -> 4; voxel B (3..6 mm): labels 2,2,1,1 -> tie -> 1
    pts = np.array([[0.0005, 0.001, 0.001], [0.001, 0.001, 0.001], [0.002, 0.001, 0.001],
                    [0.0025, 0.002, 0.002], [0.0015, 0.002, 0.002],
                    [0.0035, 0.001, 0.001], [0.004, 0.001, 0.001], [0.005, 0.001, 0.001],
                    [0.0055, 0.001, 0.001]])
    labels = np.array([4, 4, 4, 1, 1, 2, 2, 1, 1])
    p, lab = voxel_grid(pts, labels, 0.003)
    assert len(p) == 2 and p.dtype == np.float32 and lab.dtype == np.uint8
    order = np.argsort(p[:, 0])
    assert list(lab[order]) == [4, 1]
    assert np.allclose(p[order[0]], pts[:5].mean(axis=0), atol=1e-7)
    assert np.allclose(p[order[1]], pts[5:].mean(axis=0), atol=1e-7)
    p2, none = voxel_grid(pts, None, 0.003)
    assert none is None and np.allclose(np.sort(p2[:, 0]), np.sort(p[:, 0]))
    with pytest.raises(ValueError, match="labels"):
        voxel_grid(pts, labels + 10, 0.003)


def test_crop_in_world_and_camera_frames():
    X_WC = RigidTransform(RotationMatrix.MakeXRotation(np.pi), [0.5, 0.0, 1.0])  # looking down
    pts_C = np.array([[0.0, 0.0, 1.0], [0.0, 0.0, 0.5], [0.4, 0.0, 1.0]])      # W: (0.5,0,0), z=.5, x=.9
    cfg = PreprocessConfig(crop_frame="W", crop_min=[0.3, -0.2, -0.05], crop_max=[0.7, 0.2, 0.2])
    assert list(crop_mask(pts_C, X_WC, cfg)) == [True, False, False]
    cfg_c = PreprocessConfig(crop_frame="C", crop_min=[-0.1, -0.1, 0.4], crop_max=[0.1, 0.1, 1.1])
    assert list(crop_mask(pts_C, X_WC, cfg_c)) == [True, True, False]
    with pytest.raises(ValueError, match="crop_frame"):
        crop_mask(pts_C, X_WC, dataclasses.replace(cfg, crop_frame="Q"))


def _table_scene(seed=0):
    """A camera 0.5 m above a table (z = 0 of W) with a 4 cm tall box and a few outliers; in C."""
    rng = np.random.default_rng(seed)
    g = np.arange(-0.15, 0.15, 0.001)
    xx, yy = np.meshgrid(g, g)
    table = np.column_stack([xx.ravel() + 0.55, yy.ravel(), rng.normal(0, 1e-4, xx.size)])
    inside = (np.abs(table[:, 0] - 0.55) < 0.04) & (np.abs(table[:, 1]) < 0.04)
    top = table[inside] + [0, 0, 0.04]
    table = table[~inside]
    outliers = np.column_stack([rng.uniform(0.45, 0.65, 30), rng.uniform(-0.1, 0.1, 30),
                                rng.uniform(0.08, 0.2, 30)])
    p_W = np.vstack([table, top, outliers])
    labels = np.r_[np.zeros(len(table), int), np.full(len(top), 3), np.full(len(outliers), 6)]
    X_WC = RigidTransform(RotationMatrix.MakeXRotation(np.pi), [0.55, 0.0, 0.5])
    X_CW = X_WC.inverse()
    p_C = (X_CW.rotation().matrix() @ p_W.T).T + X_CW.translation()
    return p_C.astype(np.float32), labels, X_WC


def test_table_removed_box_kept_outliers_dropped():
    p_C, labels, X_WC = _table_scene()
    cfg = PreprocessConfig()
    pts, lab = preprocess(p_C, labels, X_WC, cfg)
    assert 0 < len(pts) and set(np.unique(lab)) == {3}          # table and outliers gone
    assert abs(len(pts) - (80 / 3) ** 2) < 0.15 * (80 / 3) ** 2  # the 8 x 8 cm top at 3 mm voxels
    # without table removal the table stays (as a 3 mm grid)
    pts2, lab2 = preprocess(p_C, labels, X_WC, dataclasses.replace(cfg, remove_plane=False))
    assert (lab2 == 0).sum() > 5000
    # a tilted plane is not a table
    X_tilt = RigidTransform(RotationMatrix.MakeYRotation(0.8), [0, 0, 0]) @ X_WC
    keep, plane = table_plane_mask(p_C.astype(float), X_tilt, cfg)
    assert plane is None and keep.all()


def test_reference_order_and_prevoxel_order_agree():
    p_C, labels, X_WC = _table_scene(1)
    a, la = preprocess(p_C, labels, X_WC, PreprocessConfig(prevoxel_size=0.0))
    b, lb = preprocess(p_C, labels, X_WC, PreprocessConfig(prevoxel_size=0.0015))
    c, lc = preprocess(p_C, labels, X_WC, PreprocessConfig())
    for q, lq in ((b, lb), (c, lc)):
        assert abs(len(q) - len(a)) <= 0.04 * len(a)   # SOR trims a few edge voxels differently
        d = np.linalg.norm(q[:, None, :] - a[None, :200, :], axis=2).min(axis=0)
        assert np.median(d) < 1e-4
        assert set(np.unique(lq)) == set(np.unique(la))


def test_deterministic_and_empty():
    p_C, labels, X_WC = _table_scene(2)
    a = preprocess(p_C, labels, X_WC, PreprocessConfig())
    b = preprocess(p_C, labels, X_WC, PreprocessConfig())
    assert np.array_equal(a[0], b[0]) and np.array_equal(a[1], b[1])
    e, el = preprocess(np.zeros((0, 3)), np.zeros(0, int), X_WC, PreprocessConfig())
    assert e.shape == (0, 3) and el.shape == (0,)
    nan = np.full((10, 3), np.nan)
    assert len(preprocess(nan, None, X_WC, PreprocessConfig())[0]) == 0
    with pytest.raises(ValueError, match="differ in length"):
        preprocess(p_C, labels[:-1], X_WC, PreprocessConfig())
