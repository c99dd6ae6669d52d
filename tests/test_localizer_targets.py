"""Clip targets at arc-length fractions, clip poses through the trocar, operator adjustments."""

import numpy as np
import pytest

from lapclip.systems.localizer.adjust import move_target, reorder_targets, set_spacing, sort_along_vessel
from lapclip.systems.localizer.spline import fit_vessel_spline
from lapclip.systems.localizer.targets import clip_rotation, make_targets, nan_target

P_WR = np.array([0.60, 0.0, 0.24])
MIN_ANGLE = np.radians(45)
R_ARC, A0, TH = 0.04, -0.7, 1.4  # horizontal circle arc around (0.6, -0.04, 0.04): runs mostly along +x


def arc_point(a):
    return np.array([0.60 + R_ARC * np.sin(a), -0.04 + R_ARC * np.cos(a), 0.04])


@pytest.fixture(scope="module")
def spline_W():
    a = np.linspace(A0, A0 + TH, 60)
    return fit_vessel_spline(np.array([arc_point(x) for x in a]), 0.0, "W", course=np.array([1.0, 0, 0]))


def test_targets_at_arc_length_fractions(spline_W):
    targets = make_targets(spline_W, "cystic_duct", [0.35, 0.5, 0.65], P_WR, MIN_ANGLE)
    assert [t.index for t in targets] == [0, 1, 2]
    for t, f in zip(targets, (0.35, 0.5, 0.65)):
        assert t.found and t.fraction == pytest.approx(f)
        np.testing.assert_allclose(t.p_W, arc_point(A0 + f * TH), atol=2e-6)
        a = A0 + f * TH
        np.testing.assert_allclose(t.tangent_W, [np.cos(a), -np.sin(a), 0.0], atol=1e-4)


def test_clip_pose_orthonormal_jaw_normal_along_tangent_shaft_through_trocar(spline_W):
    for t in make_targets(spline_W, "cystic_artery", [0.1, 0.35, 0.5, 0.65, 0.9], P_WR, MIN_ANGLE):
        R = t.X_WT.rotation().matrix()
        np.testing.assert_allclose(R.T @ R, np.eye(3), atol=1e-12)
        assert np.linalg.det(R) == pytest.approx(1.0)
        x, y, z = R.T
        np.testing.assert_allclose(t.X_WT.translation(), t.p_W)
        shaft = t.p_W - P_WR
        np.testing.assert_allclose(np.cross(z, shaft), 0.0, atol=1e-12)  # shaft line through the trocar
        assert z @ shaft > 0  # out of the tool end, into the body
        # jaw normal = tangent with its shaft component removed: as close to the tangent as allowed
        proj = t.tangent_W - (t.tangent_W @ z) * z
        np.testing.assert_allclose(y, proj / np.linalg.norm(proj), atol=1e-12)
        np.testing.assert_allclose(x, np.cross(y, z), atol=1e-12)
        assert y @ t.tangent_W > 0.7


def test_jaw_normal_exact_when_vessel_crosses_shaft():
    R, angle = clip_rotation(np.array([1.0, 0.0, 0.0]), np.array([0.0, 0.0, -1.0]))
    np.testing.assert_allclose(R[:, 1], [1, 0, 0], atol=1e-15)
    np.testing.assert_allclose(R[:, 2], [0, 0, -1], atol=1e-15)
    assert angle == pytest.approx(np.pi / 2)


def test_flag_when_vessel_runs_along_the_shaft():
    # a vessel pointing almost at the trocar: the shaft is within ~10 deg of it
    p0 = np.array([0.60, 0.0, 0.04])
    d = np.array([np.sin(np.radians(10)), 0.0, np.cos(np.radians(10))])
    steep = fit_vessel_spline(np.linspace(p0, p0 + 0.05 * d, 20), 0.0, course=np.array([1.0, 0, 0]))
    t = make_targets(steep, "cystic_duct", [0.5], P_WR, MIN_ANGLE)[0]
    assert any("too little room" in f for f in t.flags)
    R = t.X_WT.rotation().matrix()
    np.testing.assert_allclose(R.T @ R, np.eye(3), atol=1e-12)
    flat = fit_vessel_spline(np.linspace([0.57, 0, 0.04], [0.63, 0, 0.04], 20), 0.0)
    assert not any("room" in f for f in make_targets(flat, "cystic_duct", [0.5], P_WR, MIN_ANGLE)[0].flags)
    R_par, angle = clip_rotation(np.array([0.0, 0.0, 1.0]), np.array([0.0, 0.0, 1.0]))
    np.testing.assert_allclose(R_par.T @ R_par, np.eye(3), atol=1e-12)
    assert angle == 0.0


def test_missing_spline_gives_nan_targets():
    ts = make_targets(None, "cystic_artery", [0.35, 0.5, 0.65], P_WR, MIN_ANGLE)
    assert len(ts) == 3 and all(not t.found and np.isnan(t.p_W).all() and np.isnan(t.tangent_W).all() for t in ts)
    assert np.isnan(nan_target("cystic_duct", 0, 0.5).X_WT.translation()).all()


def test_move_target_by_arc_length(spline_W):
    t = make_targets(spline_W, "cystic_duct", [0.5], P_WR, MIN_ANGLE)[0]
    moved = move_target(t, spline_W, 0.005, P_WR, MIN_ANGLE)
    assert moved.fraction == pytest.approx(0.5 + 0.005 / spline_W.length)
    np.testing.assert_allclose(moved.p_W, arc_point(A0 + TH * 0.5 + 0.005 / R_ARC), atol=2e-6)
    assert not np.allclose(moved.X_WT.rotation().matrix(), t.X_WT.rotation().matrix())
    back = move_target(moved, spline_W, -0.005, P_WR, MIN_ANGLE)
    np.testing.assert_allclose(back.p_W, t.p_W, atol=1e-9)
    clamped = move_target(t, spline_W, 1.0, P_WR, MIN_ANGLE)
    assert clamped.fraction == pytest.approx(1.0) and any("clamped" in f for f in clamped.flags)
    with pytest.raises(ValueError):
        move_target(nan_target("cystic_duct", 0, 0.5), None, 0.01, P_WR, MIN_ANGLE)
    with pytest.raises(ValueError):
        move_target(t, spline_W, float("nan"), P_WR, MIN_ANGLE)


def test_set_spacing_and_reorder(spline_W):
    ts = make_targets(spline_W, "cystic_duct", [0.35, 0.5, 0.65], P_WR, MIN_ANGLE)
    spaced = set_spacing(ts, spline_W, 0.008, P_WR, MIN_ANGLE)
    s = np.array([t.fraction for t in spaced]) * spline_W.length
    np.testing.assert_allclose(np.diff(s), 0.008, atol=1e-9)
    np.testing.assert_allclose(spaced[1].p_W, ts[1].p_W, atol=1e-9)
    assert [t.index for t in spaced] == [0, 1, 2]
    with pytest.raises(ValueError):
        set_spacing(ts, spline_W, 0.0, P_WR, MIN_ANGLE)
    r = reorder_targets(ts, [2, 0, 1])
    assert [t.index for t in r] == [2, 0, 1] and r[0] is not ts[2]
    with pytest.raises(ValueError):
        reorder_targets(ts, [0, 0, 1])
    assert [t.index for t in sort_along_vessel([ts[2], ts[0]])] == [0, 1]
