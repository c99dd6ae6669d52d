"""Skeleton + spline + surface correction on known curves seen as noisy, half-visible tube surfaces."""

import numpy as np
import pytest

from lapclip.diagrams.experiments.bench_localizer import bench_localizer
from lapclip.systems.geometry import look_at_pose
from lapclip.systems.localizer import synthetic as syn
from lapclip.systems.localizer.config import LocalizerConfig
from lapclip.systems.localizer.localize import localize_vessel, validate_config

CURVES = {
    "straight": (syn.straight([0.57, -0.02, 0.04], [0.63, -0.02, 0.05]), (0.0, 1.0)),
    "arc": (syn.circle_arc([0.60, -0.07, 0.0], 0.05, z=0.04), (np.pi / 2 - 0.6, np.pi / 2 + 0.6)),
    "helix": (syn.helix([0.57, 0.0, 0.04], 0.01, 0.12), (0.0, 3.0)),
}


def region(name, seed=0, camera=syn.BENCH_CAMERA_W, look_at=syn.BENCH_LOOK_AT_W, noise=1e-4):
    curve, u = CURVES[name]
    pts_W, centre_W = syn.tube_surface(curve, u, radius=0.0025, p_W_camera=camera, noise_m=noise, seed=seed)
    X_WC = look_at_pose(camera, look_at)
    return X_WC.inverse().multiply(pts_W.T).T, X_WC, centre_W


def trimmed(centre):
    k = len(centre) // 10
    return centre[k:-k]


@pytest.mark.parametrize("name", list(CURVES))
def test_centreline_recovered_from_upper_surface(name):
    pts_C, X_WC, centre_W = region(name, seed=3)
    r = localize_vessel(pts_C, X_WC, "cystic_duct", LocalizerConfig())
    assert r.status.found, r.status.reason
    d = r.spline_W.distance(trimmed(centre_W))
    assert d.mean() < 0.0003, f"{name}: {d.mean() * 1e3:.3f} mm"
    # the fitted offset is a real correction: between the half-circle centroid bound and 0
    assert 0.3 * 0.0025 < r.correction_m < 0.0025
    assert all("corrected to the centreline" in f for t in r.targets for f in t.flags[:1])


def test_without_correction_the_surface_skeleton_is_off_by_about_a_radius_fraction():
    pts_C, X_WC, centre_W = region("straight", seed=1)
    cfg = LocalizerConfig(surface_correction="none")
    r = localize_vessel(pts_C, X_WC, "cystic_duct", cfg)
    d = r.spline_W.distance(trimmed(centre_W)).mean()
    assert 0.0008 < d < 0.0025
    assert r.correction_m == 0.0 and "not corrected" in r.targets[0].flags[0]
    fixed = localize_vessel(pts_C, X_WC, "cystic_duct", LocalizerConfig(surface_correction="view_fixed"))
    assert fixed.correction_m == pytest.approx(2 * 0.0025 / np.pi)
    assert fixed.spline_W.distance(trimmed(centre_W)).mean() < d


def test_direction_and_targets_independent_of_camera_pose():
    cams = [(syn.BENCH_CAMERA_W, syn.BENCH_LOOK_AT_W),
            (np.array([0.60, -0.80, 0.70]), np.array([0.60, 0.0, 0.04])),      # from the side, rolled view
            (np.array([0.20, 0.60, 0.60]), np.array([0.60, -0.02, 0.04]))]     # from behind the neck
    results = []
    for cam, look in cams:
        pts_C, X_WC, centre_W = region("arc", seed=2, camera=cam, look_at=look)
        r = localize_vessel(pts_C, X_WC, "cystic_duct", LocalizerConfig())
        assert r.status.found
        results.append(r)
        start, end = r.spline_W.point(0.0), r.spline_W.point(r.spline_W.length)
        assert end[0] - start[0] > 0.03  # course_W = +x: gallbladder neck -> common bile duct
    mid = [r.targets[1].p_W for r in results]
    for p in mid[1:]:
        assert np.linalg.norm(p - mid[0]) < 0.001


def test_deterministic():
    pts_C, X_WC, _ = region("helix", seed=5)
    a = localize_vessel(pts_C, X_WC, "cystic_artery")
    b = localize_vessel(pts_C.copy(), X_WC, "cystic_artery")
    np.testing.assert_array_equal(a.skeleton.nodes, b.skeleton.nodes)
    np.testing.assert_array_equal(a.spline_C.bspline.c, b.spline_C.bspline.c)
    assert [t.p_W.tolist() for t in a.targets] == [t.p_W.tolist() for t in b.targets]


def test_point_order_does_not_matter():
    pts_C, X_WC, _ = region("straight", seed=4)
    a = localize_vessel(pts_C, X_WC, "cystic_duct")
    perm = np.random.default_rng(0).permutation(len(pts_C))
    b = localize_vessel(pts_C[perm], X_WC, "cystic_duct")
    for ta, tb in zip(a.targets, b.targets):
        assert np.linalg.norm(ta.p_W - tb.p_W) < 2e-4


@pytest.mark.parametrize("bad, why", [
    (np.zeros((0, 3)), "0 points < 15"),
    (np.full((40, 3), np.nan), "0 points < 15"),
    (np.tile([[0.1, 0.0, 1.3]], (50, 1)), "1 points < 15"),
    (np.random.default_rng(0).normal([0.1, 0.0, 1.3], 0.003, (80, 3)), "blob"),
    (np.random.default_rng(1).normal([0.1, 0.0, 1.3], 0.003, (10, 3)), "10 points < 15"),
])
def test_bad_regions_give_a_reason_and_nan_targets(bad, why):
    X_WC = look_at_pose(syn.BENCH_CAMERA_W, syn.BENCH_LOOK_AT_W)
    r = localize_vessel(bad, X_WC, "cystic_artery")
    assert not r.status.found and why in r.status.reason and r.status.reason.startswith("cystic_artery")
    assert len(r.targets) == 3 and all(not t.found and np.isnan(t.p_W).all() for t in r.targets)
    assert all(t.p_W.shape == (3,) and t.tangent_W.shape == (3,) for t in r.targets)


def test_collinear_and_partly_bad_points_still_fit():
    X_WC = look_at_pose(syn.BENCH_CAMERA_W, syn.BENCH_LOOK_AT_W)
    line = np.linspace([0.0, 0.0, 1.2], [0.05, 0.0, 1.2], 30)
    r = localize_vessel(line, X_WC, "cystic_duct", LocalizerConfig(surface_correction="none"))
    assert r.status.found and r.spline_C.length == pytest.approx(0.05, abs=0.004)
    pts_C, X_WC, centre_W = region("straight", seed=0)
    noisy = np.vstack([pts_C, np.full((5, 3), np.nan), pts_C[:10]])  # NaN rows and duplicates
    r2 = localize_vessel(noisy, X_WC, "cystic_duct")
    assert r2.status.found and any("non-finite" in n for n in r2.notes) and any("duplicated" in n for n in r2.notes)
    assert r2.spline_W.distance(trimmed(centre_W)).mean() < 0.0003


def test_points_off_the_tube_are_left_out_and_the_spline_made_again():
    """A stretch of points 8 mm beside the vessel (a support rod or tissue the segmentation let into the
    region) bends a plain fit by a millimetre; the refit leaves the points farther than outlier_m from
    the spline out and says so."""
    pts_C, X_WC, centre_W = region("straight", seed=2)
    centre_C = X_WC.inverse().multiply(centre_W.T).T
    axis = centre_C[-1] - centre_C[0]
    length = np.linalg.norm(axis)
    axis /= length
    side = np.cross(axis, [0.0, 0.0, 1.0])
    side /= np.linalg.norm(side)
    rng = np.random.default_rng(0)
    t = rng.uniform(0.6, 0.9, 20) * length
    beside = centre_C[0] + t[:, None] * axis + 0.008 * side + rng.normal(0, 5e-4, (20, 3))
    dirty = np.vstack([pts_C, beside])
    plain = localize_vessel(dirty, X_WC, "cystic_duct", LocalizerConfig(outlier_m=0.0))
    robust = localize_vessel(dirty, X_WC, "cystic_duct", LocalizerConfig())
    err = {k: r.spline_W.distance(trimmed(centre_W)).mean() for k, r in (("plain", plain), ("robust", robust))}
    assert err["plain"] > 0.0008 and err["robust"] < 0.0003, err
    assert any("farther than 5.0 mm from the spline left out" in n for n in robust.notes)
    clean = localize_vessel(pts_C, X_WC, "cystic_duct", LocalizerConfig())
    assert not any("left out" in n for n in clean.notes)  # a clean tube loses no point
    # a refit that would drop over outlier_max_fraction of the points keeps the spline it has
    capped = localize_vessel(dirty, X_WC, "cystic_duct", LocalizerConfig(outlier_max_fraction=0.05))
    assert capped.spline_W.distance(trimmed(centre_W)).mean() == pytest.approx(err["plain"])


def test_validate_config_rejects_bad_settings():
    with pytest.raises(ValueError, match="surface_correction"):
        validate_config(LocalizerConfig(surface_correction="sideways"))
    with pytest.raises(ValueError, match="course_W"):
        validate_config(LocalizerConfig(course_W=[0.0, 0.0, 0.0]))
    with pytest.raises(ValueError, match="outlier_m"):
        validate_config(LocalizerConfig(outlier_m=-0.001))
    validate_config(LocalizerConfig())


def test_bench_reports_per_region_time():
    out = bench_localizer(repeats=1, n_regions=2)
    assert out["localizer_ms_p50"] > 0 and out["localizer_region_points"] >= 15


def test_tube_fit_removes_the_bias_of_an_unevenly_visible_arc():
    # one flank of the vessel hidden (as by the liver or a drop-out): the visible arc's centroid moves
    # sideways; a single view offset keeps that lateral bias, the tube fit does not
    curve, u = CURVES["straight"]
    pts_W, centre_W = syn.tube_surface(curve, u, radius=0.0025, p_W_camera=syn.BENCH_CAMERA_W, voxel=0.0015,
                                       seed=0)
    t = (centre_W[-1] - centre_W[0]) / np.linalg.norm(centre_W[-1] - centre_W[0])
    foot = centre_W[0] + np.outer((pts_W - centre_W[0]) @ t, t)
    v = foot - syn.BENCH_CAMERA_W
    v -= np.outer(v @ t, t)
    v /= np.linalg.norm(v, axis=1, keepdims=True)
    across = np.cross(t, v)
    keep = np.sum((pts_W - foot) * across, axis=1) > -0.0008  # drop one flank
    X_WC = look_at_pose(syn.BENCH_CAMERA_W, syn.BENCH_LOOK_AT_W)
    pts_C = X_WC.inverse().multiply(pts_W[keep].T).T
    err = {}
    for mode in ("view", "tube"):
        r = localize_vessel(pts_C, X_WC, "cystic_duct", LocalizerConfig(surface_correction=mode))
        err[mode] = r.spline_W.distance(trimmed(centre_W)).mean()
    assert err["tube"] < 0.2e-3 < err["view"], err


def test_sparse_region_ends_are_not_shortened():
    pts_C, X_WC, centre_W = region("straight", seed=0)
    sparse = pts_C[::2]  # ~50 points, as the phantom's 1.3 m view gives
    r = localize_vessel(sparse, X_WC, "cystic_duct")
    true_len = np.sum(np.linalg.norm(np.diff(centre_W, axis=0), axis=1))
    assert r.spline_W.length > true_len - 0.006
    assert r.spline_W.distance(trimmed(centre_W)).mean() < 0.0003
