"""Preprocessing's and the simulated camera's C++ passes (systems/native/cloud_kernels.cpp) against the numpy path
they replace: the same pre-voxels, the same flying-pixel mask, the same table plane (to rounding), the same
preprocessed cloud, the same incidence cosines and back-projected points (bit for bit)."""

import dataclasses

import numpy as np
import pytest
from native_build import native_kernels_or_skip
from pydrake.math import RigidTransform, RollPitchYaw

from lapclip.systems.pointcloud import preprocess as pp
from lapclip.systems.pointcloud.config import PreprocessConfig


@pytest.fixture(scope="module")
def native():
    return native_kernels_or_skip()


@pytest.fixture
def numpy_only(monkeypatch):
    monkeypatch.setattr(pp, "_native", lambda: None)


def _capture(seed=0, n_table=60000, n_organ=30000, n_fly=300):
    """A raw capture in C (float32): a noisy table at z = 0 of W, two organs and a tube on it, flying pixels and
    NaN rows; the camera 0.6 m above, tilted."""
    rng = np.random.default_rng(seed)
    table = np.c_[rng.uniform(0.25, 0.85, (n_table, 2)) - [0, 0.3], rng.normal(0, 2e-4, n_table)]
    u = rng.normal(size=(n_organ, 3))
    u /= np.linalg.norm(u, axis=1, keepdims=True)
    organ = np.where(np.arange(n_organ)[:, None] % 2 == 0, [0.5, 0.05, 0.02] + u * [0.08, 0.05, 0.03],
                     [0.65, -0.1, 0.015] + u * [0.04, 0.03, 0.02])
    organ = organ[organ[:, 2] > 0.002]
    t = rng.uniform(0, 1, 8000)
    ang = rng.uniform(0, 2 * np.pi, 8000)
    tube = np.c_[0.4 + 0.25 * t, -0.15 + 0.1 * t + 0.0025 * np.cos(ang), 0.01 + 0.0025 * np.sin(ang)]
    fly = np.c_[rng.uniform(0.3, 0.8, n_fly), rng.uniform(-0.25, 0.25, n_fly), rng.uniform(0.0, 0.25, n_fly)]
    pts_W = np.vstack([table, organ, tube, fly])
    labels = np.r_[np.zeros(len(table)), np.full(len(organ), 3), np.full(len(tube), 5), rng.integers(0, 7, n_fly)]
    X_WC = RigidTransform(RollPitchYaw(np.pi - 0.3, 0.05, 0.1), [0.55, 0.0, 0.6])
    pts_C = X_WC.inverse().multiply(pts_W.T).T
    order = rng.permutation(len(pts_C))
    pts_C, labels = pts_C[order], labels[order].astype(np.int64)
    pts_C[rng.choice(len(pts_C), 500, replace=False)] = np.nan
    return pts_C.astype(np.float32), labels, X_WC


CONFIG = PreprocessConfig()


@pytest.mark.parametrize("dtype", [np.float32, np.float64])
@pytest.mark.parametrize("frame", ["W", "C"])
def test_crop_prevoxel_equals_crop_mask_and_voxel_reduce(native, dtype, frame):
    pts, labels, X_WC = _capture()
    pts = pts.astype(dtype)
    cfg = CONFIG if frame == "W" else dataclasses.replace(CONFIG, crop_frame="C", crop_min=[-0.3, -0.3, 0.3],
                                                          crop_max=[0.3, 0.3, 0.7])
    keep = pp.crop_mask(pts, X_WC, cfg)
    assert 0.3 < keep.mean() < 1.0
    ref = pp._voxel_reduce(pts[keep].astype(np.float64), None, None, cfg.prevoxel_size, labels=labels[keep])
    got = pp._native_crop_prevoxel(pts, labels, X_WC, cfg)
    assert got is not None
    assert np.array_equal(got[0], ref[0])  # bit for bit: each sum in capture order
    assert np.array_equal(got[1], ref[1]) and np.array_equal(got[2], ref[2])
    assert got[0].dtype == np.float64 and got[1].dtype == np.int64 and got[2].dtype == np.int64
    means, counts, lc = pp._native_crop_prevoxel(pts, None, X_WC, cfg)
    assert lc is None and np.array_equal(means, ref[0]) and np.array_equal(counts, ref[1])


def test_crop_prevoxel_leaves_the_numpy_path_its_errors_and_edge_cases(native):
    pts, labels, X_WC = _capture(1, n_table=2000, n_organ=1000, n_fly=10)
    bad = labels.copy()
    bad[np.flatnonzero(pp.crop_mask(pts, X_WC, CONFIG))[0]] = 9  # out of range inside the box: numpy says so
    assert pp._native_crop_prevoxel(pts, bad, X_WC, CONFIG) is None
    with pytest.raises(ValueError, match=r"labels must be in \[0, 7\)"):
        pp.preprocess(pts, bad, X_WC, CONFIG)
    outside = labels.copy()
    outside[~pp.crop_mask(pts, X_WC, CONFIG)] = 9  # out of range but cropped away: fine on both paths
    assert pp._native_crop_prevoxel(pts, outside, X_WC, CONFIG) is not None
    empty = pp._native_crop_prevoxel(pts + np.float32(10.0), labels, X_WC, CONFIG)  # nothing in the box
    assert empty[0].shape == (0, 3) and empty[1].shape == (0,) and empty[2].shape == (0, 7)
    open_box = dataclasses.replace(CONFIG, crop_min=[-np.inf] * 3, crop_max=[np.inf] * 3)
    got = pp._native_crop_prevoxel(pts, None, X_WC, open_box)  # NaN rows dropped by the finiteness test
    keep = pp.crop_mask(pts, X_WC, open_box)
    ref = pp._voxel_reduce(pts[keep].astype(np.float64), None, None, CONFIG.prevoxel_size)
    assert np.array_equal(got[0], ref[0]) and np.array_equal(got[1], ref[1])
    far = pts.copy()
    far[0] = [1e9, 1e9, 1e9]  # a grid too large for its bitmap: numpy's path
    assert pp._native_crop_prevoxel(far, None, X_WC, open_box) is None
    with pytest.raises(ValueError, match="crop_frame"):
        pp._native_crop_prevoxel(pts, None, X_WC, dataclasses.replace(CONFIG, crop_frame="Q"))


@pytest.mark.parametrize("dtype", [np.float32, np.float64])
def test_points_on_the_crop_boxs_faces_are_cropped_as_numpy_crops_them(native, dtype):
    _, _, X_WC = _capture()
    rng = np.random.default_rng(0)
    faces = []
    for axis in range(3):  # points on each face of the W box, a rounding step either side included
        for bound in (CONFIG.crop_min, CONFIG.crop_max):
            p = np.c_[rng.uniform(CONFIG.crop_min[0], CONFIG.crop_max[0], 500),
                      rng.uniform(CONFIG.crop_min[1], CONFIG.crop_max[1], 500),
                      rng.uniform(CONFIG.crop_min[2], CONFIG.crop_max[2], 500)]
            p[:, axis] = bound[axis] + rng.choice([-1e-12, 0.0, 1e-12], 500)
            faces.append(p)
    pts = X_WC.inverse().multiply(np.vstack(faces).T).T.astype(dtype)
    keep = pp.crop_mask(pts, X_WC, CONFIG)
    assert 0.2 < keep.mean() < 0.8
    ref = pp._voxel_reduce(pts[keep].astype(np.float64), None, None, CONFIG.prevoxel_size)
    got = pp._native_crop_prevoxel(pts, None, X_WC, CONFIG)
    assert np.array_equal(got[0], ref[0]) and np.array_equal(got[1], ref[1])


def test_voxel_neighbour_max_gives_the_dense_grids_mask(native, monkeypatch):
    pts, _, X_WC = _capture(2)
    pv, w, _ = pp._voxel_reduce(pts[pp.crop_mask(pts, X_WC, CONFIG)].astype(np.float64), None, None, 0.003)
    dup = np.vstack([pv, pv[:40]])  # two points in one voxel: the first one's count is the voxel's
    wd = np.r_[w, w[:40] + 7]
    for points, weights in ((pv, w), (dup, wd)):
        for max_points, ratio in ((2, 0.0), (3, 0.25), (50, 0.5)):
            got = pp.sparse_voxel_mask(points, weights, 0.003, max_points, ratio)
            with monkeypatch.context() as m:
                m.setattr(pp, "_native", lambda: None)
                ref = pp.sparse_voxel_mask(points, weights, 0.003, max_points, ratio)
            assert np.array_equal(got, ref)
            assert 0 < (~got).sum() < len(got)
    assert native.voxel_neighbour_max(np.zeros((0, 3)), np.zeros(0, np.int64), 0.003).shape == (0,)
    column = np.c_[np.zeros(100), np.zeros(100), np.arange(100) * 0.003 + 0.0015]  # 100 cells deep: numpy's path
    assert native.voxel_neighbour_max(column, np.ones(100, np.int64), 0.003) is None
    f32 = np.array([[0, 0, 0], [10 * 0.003, 0, 0], [8.5 * 0.003, 0, 0]], np.float32)  # float32: numpy's own path
    with monkeypatch.context() as m:
        m.setattr(pp, "_native", lambda: None)
        ref32 = pp.sparse_voxel_mask(f32, np.ones(3, np.int64), 0.003, 2, 0.0)
    assert np.array_equal(pp.sparse_voxel_mask(f32, np.ones(3, np.int64), 0.003, 2, 0.0), ref32)
    assert native.voxel_neighbour_max(np.array([[0.0, 0, 0], [1e6, 0, 0]]), np.ones(2, np.int64), 1e-5) is None
    with pytest.raises(ValueError, match="weights"):
        native.voxel_neighbour_max(pv, w[:-1], 0.003)


def test_plane_refinement_agrees_to_rounding(native, monkeypatch):
    pts, _, X_WC = _capture(3)
    pv, _, _ = pp._voxel_reduce(pts[pp.crop_mask(pts, X_WC, CONFIG)].astype(np.float64), None, None, 0.003)
    n = X_WC.rotation().matrix().T @ [0.0, 0.0, 1.0]  # the table's normal in C, tilted a little
    start = np.r_[n + [0.02, -0.01, 0.0], 0.0]
    start[3] = -start[:3] @ X_WC.inverse().translation() / np.linalg.norm(start[:3])
    got = pp.refine_plane(pv, start, 0.01)
    monkeypatch.setattr(pp, "_native", lambda: None)
    ref = pp.refine_plane(pv, start, 0.01)
    np.testing.assert_allclose(got, ref, rtol=0, atol=1e-12)
    assert abs(ref[:3] @ n) > 0.9999  # it found the table
    band = np.abs(pv @ ref[:3] + ref[3]) <= 1e-3
    count, mean, scatter = native.plane_band_moments(pv, band)
    inl = pv[band]
    assert count == len(inl)
    assert np.array_equal(mean, inl.mean(0))  # summed row after row, as numpy sums along the first axis
    np.testing.assert_allclose(scatter, (inl - inl.mean(0)).T @ (inl - inl.mean(0)), rtol=1e-10, atol=1e-16)


@pytest.mark.parametrize("with_labels", [False, True])
def test_preprocess_native_equals_numpy(native, monkeypatch, with_labels):
    pts, labels, X_WC = _capture(4)
    labels = labels if with_labels else None
    got_pts, got_lab = pp.preprocess(pts, labels, X_WC, CONFIG)
    monkeypatch.setattr(pp, "_native", lambda: None)
    ref_pts, ref_lab = pp.preprocess(pts, labels, X_WC, CONFIG)
    assert 1000 < len(ref_pts) < 0.2 * len(pts)
    assert np.array_equal(got_pts, ref_pts)
    assert (got_lab is None and ref_lab is None) or np.array_equal(got_lab, ref_lab)


@pytest.mark.parametrize("k, rounded", [(2, False), (12, False), (12, True), (50, False)])
def test_outlier_inliers_is_open3ds_mask(native, monkeypatch, k, rounded):
    rng = np.random.default_rng(k)
    pts = np.vstack([rng.normal(0, 0.05, (6000, 3)) * [1, 1, 0.1], rng.uniform(-0.3, 0.3, (120, 3))])
    if rounded:  # ties and duplicated points
        pts = np.round(pts, 3)
    got = pp.statistical_outlier_mask(pts, k, 2.0)
    monkeypatch.setattr(pp, "_native", lambda: None)
    ref = pp.statistical_outlier_mask(pts, k, 2.0)
    assert np.array_equal(got, ref)
    assert 0 < (~ref).sum() < 0.1 * len(pts)
    with pytest.raises(ValueError, match="finite"):
        native.outlier_inliers(np.array([[0.0, 0, 0], [np.nan, 0, 0], [1.0, 0, 0]]), 1, 2.0)


def test_outlier_removal_refuses_a_ratio_open3d_refuses(native):
    pts = np.random.default_rng(0).normal(size=(500, 3))
    with pytest.raises(RuntimeError, match="ratio"):  # open3d's own error, as without the kernels
        pp.statistical_outlier_mask(pts, 12, 0.0)


def _depth_image(seed=0, h=120, w=160):
    """A depth image (float32, m) of a tilted plane with a raised box (depth discontinuities), a sphere cap,
    missing returns (NaN), an inf, zero and negative depths."""
    rng = np.random.default_rng(seed)
    v, u = np.mgrid[0:h, 0:w].astype(np.float64)
    z = 0.8 + 4e-4 * u + 2e-4 * v
    z[30:60, 40:90] -= 0.05
    cap = (u - 120) ** 2 + (v - 80) ** 2 < 400
    z[cap] -= 0.02 * np.sqrt(1 - ((u[cap] - 120) ** 2 + (v[cap] - 80) ** 2) / 400)
    z = (z + rng.normal(0, 1e-4, z.shape)).astype(np.float32)
    z[rng.random(z.shape) < 0.05] = np.nan
    z[5, 7], z[9, 11], z[13, 17] = np.inf, 0.0, -0.3
    return z


def test_the_cameras_passes_give_numpys_image_and_points_bit_for_bit(native):
    from lapclip.systems.pointcloud.camera import depth_to_points
    from lapclip.systems.pointcloud.noise import incidence_cosine

    K = np.array([[140.0, 0, 79.5], [0, 141.0, 59.5], [0, 0, 1]])
    for seed in range(3):
        z = _depth_image(seed)
        ref = incidence_cosine(z, K, native=False)
        got = incidence_cosine(z, K)
        assert got.dtype == np.float32 and np.array_equal(got, ref)
        assert 0.5 < np.mean(ref > 0.9) < 0.95  # the plane faces the camera; edges and holes do not
        pts_ref, valid_ref = depth_to_points(z, K, native=False)
        pts, valid = depth_to_points(z[..., None], K)  # (H, W, 1) as the renderer gives it
        assert np.array_equal(valid, valid_ref) and not valid[5, 7] and not valid[13, 17]
        assert pts.dtype == np.float32 and np.array_equal(pts, pts_ref)
    tiny = np.full((2, 5), 0.5, np.float32)  # no interior pixels
    assert np.array_equal(incidence_cosine(tiny, K), np.zeros((2, 5), np.float32))
