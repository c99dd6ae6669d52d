"""ptsd task-space maths: round trips, finite-difference Jacobians, singular cases, limits."""

import numpy as np
import pytest

from lapclip.systems.rcm.kinematics import rotation_error
from lapclip.systems.rcm.plan_table import _exp_so3
from lapclip.systems.rcm.ptsd import (
    PtsdLimits,
    pose_to_ptsd,
    ptsd_jacobian,
    ptsd_rates_to_twist,
    ptsd_to_pose,
    rot_x,
    rot_y,
    rot_z,
    shaft_axis,
    twist_to_ptsd_rates,
)


def _random_ptsd(rng, pan=1.2, tilt=1.2):
    return np.array([rng.uniform(-pan, pan), rng.uniform(-tilt, tilt), rng.uniform(-3.0, 3.0),
                     rng.uniform(0.05, 0.3)])


def test_forward_map_matches_convention():
    x = np.array([0.3, -0.4, 1.1, 0.2])
    R, p = ptsd_to_pose(x)
    np.testing.assert_allclose(R, rot_x(-0.4) @ rot_y(0.3) @ rot_z(1.1), atol=1e-12)
    u = shaft_axis(0.3, -0.4)
    np.testing.assert_allclose(u, [np.sin(0.3), -np.sin(-0.4) * np.cos(0.3), np.cos(-0.4) * np.cos(0.3)])
    np.testing.assert_allclose(R[:, 2], u, atol=1e-12)
    np.testing.assert_allclose(p, 0.2 * u, atol=1e-12)
    # Spin does not move a tip on the shaft axis.
    _, p2 = ptsd_to_pose(x + [0, 0, 0.7, 0])
    np.testing.assert_allclose(p2, p, atol=1e-12)


@pytest.mark.parametrize("with_offset", [False, True])
def test_round_trip_pose_ptsd_pose(with_offset):
    rng = np.random.default_rng(3)
    for _ in range(300):
        x = _random_ptsd(rng)
        o = rng.uniform(-0.005, 0.005, 3) if with_offset else None
        R, p = ptsd_to_pose(x, o)
        y, mis = pose_to_ptsd(R, p, o, iterations=40)
        R2, p2 = ptsd_to_pose(y, o)
        np.testing.assert_allclose(p2, p, atol=1e-9)
        np.testing.assert_allclose(R2, R, atol=1e-7)
        assert mis < 1e-6
        if not with_offset:   # unique with |pan| < 90 deg and spin wrapped into (-pi, pi]
            np.testing.assert_allclose(y, x, atol=1e-9)


def test_target_on_rcm_axis_is_regular():
    for spin in (-2.0, 0.0, 0.5):
        R = rot_z(spin)
        y, mis = pose_to_ptsd(R, np.array([0.0, 0.0, 0.12]))
        np.testing.assert_allclose(y, [0.0, 0.0, spin, 0.12], atol=1e-12)
        assert mis < 1e-9


def test_pan_ninety_degrees_keeps_reference_tilt():
    # Shaft along R's x axis: tilt is undefined; the reference tilt is kept and the pose is still exact.
    x = np.array([np.pi / 2, 0.3, 0.4, 0.1])
    R, p = ptsd_to_pose(x)
    y, _ = pose_to_ptsd(R, p, ptsd_ref=np.array([0.0, 0.3, 0.0, 0.0]))
    assert np.all(np.isfinite(y))
    assert abs(y[1] - 0.3) < 1e-9
    R2, p2 = ptsd_to_pose(y)
    np.testing.assert_allclose(p2, p, atol=1e-12)
    np.testing.assert_allclose(R2, R, atol=1e-9)
    # Just beyond 90 deg the map stays continuous in position (no arctan branch flip).
    for pan in (np.pi / 2 - 1e-7, np.pi / 2 + 1e-7):
        R, p = ptsd_to_pose([pan, 0.2, 0.0, 0.1])
        y, _ = pose_to_ptsd(R, p, ptsd_ref=np.array([0.0, 0.2, 0.0, 0.0]))
        np.testing.assert_allclose(ptsd_to_pose(y)[1], p, atol=1e-10)


def test_misaligned_target_reports_angle_and_keeps_position():
    R = rot_x(0.2)          # target z axis tilted 0.2 rad from the line through the RCM
    p = np.array([0.0, 0.0, 0.15])
    y, mis = pose_to_ptsd(R, p)
    assert mis == pytest.approx(0.2, abs=1e-9)
    np.testing.assert_allclose(ptsd_to_pose(y)[1], p, atol=1e-12)


def test_bad_input_raises_clear_error():
    with pytest.raises(ValueError, match="NaN"):
        pose_to_ptsd(np.eye(3), np.array([np.nan, 0.0, 0.1]))
    with pytest.raises(ValueError, match="too close"):
        pose_to_ptsd(np.eye(3), np.array([0.0, 0.0, 0.001]), offset_T=np.array([0.01, 0.0, 0.0]))


@pytest.mark.parametrize("with_offset", [False, True])
def test_jacobian_matches_finite_differences(with_offset):
    rng = np.random.default_rng(5)
    h = 1e-6
    for _ in range(50):
        x = _random_ptsd(rng)
        o = rng.uniform(-0.01, 0.01, 3) if with_offset else None
        J = ptsd_jacobian(x, o)
        R0, p0 = ptsd_to_pose(x, o)
        for i in range(4):
            dx = np.zeros(4)
            dx[i] = h
            Rp, pp = ptsd_to_pose(x + dx, o)
            Rm, pm = ptsd_to_pose(x - dx, o)
            v_fd = (pp - pm) / (2 * h)
            w_fd = (rotation_error(Rm, Rp)) / (2 * h)     # spatial angular velocity in R
            np.testing.assert_allclose(J[3:, i], v_fd, atol=1e-7)
            np.testing.assert_allclose(J[:3, i], w_fd, atol=1e-7)


def test_rates_twist_round_trip_and_note_formulas():
    rng = np.random.default_rng(7)
    for _ in range(100):
        x = _random_ptsd(rng)
        xd = rng.normal(size=4)
        V = ptsd_rates_to_twist(x, xd)
        np.testing.assert_allclose(twist_to_ptsd_rates(x, V), xd, atol=1e-8)
        # docs/reference/rcm-math.md: v = depth (du/dp pdot + du/dt tdot) + u ddot; omega = (tdot, pdot c_t, pdot
        # s_t) + sdot u
        p, t, d = x[0], x[1], x[3]
        du_dp = np.array([np.cos(p), np.sin(t) * np.sin(p), -np.cos(t) * np.sin(p)])
        du_dt = np.array([0.0, -np.cos(t) * np.cos(p), -np.sin(t) * np.cos(p)])
        u = shaft_axis(p, t)
        np.testing.assert_allclose(V[3:], d * (du_dp * xd[0] + du_dt * xd[1]) + u * xd[3], atol=1e-12)
        np.testing.assert_allclose(V[:3], np.array([xd[1], xd[0] * np.cos(t), xd[0] * np.sin(t)]) + xd[2] * u,
                                   atol=1e-12)


def test_rotation_error_and_exp_are_inverse():
    rng = np.random.default_rng(11)
    for _ in range(100):
        w = rng.normal(size=3)
        w *= rng.uniform(0.0, 3.1) / np.linalg.norm(w)
        R0 = _exp_so3(rng.normal(size=3))
        R1 = _exp_so3(w) @ R0
        np.testing.assert_allclose(rotation_error(R0, R1), w, atol=1e-7)
    # Near pi the axis is still recovered (up to sign).
    w = np.array([0.0, 0.6, 0.8]) * (np.pi - 1e-9)
    e = rotation_error(np.eye(3), _exp_so3(w))
    assert abs(abs(e @ w) / (np.linalg.norm(e) * np.linalg.norm(w)) - 1.0) < 1e-6


def test_limits_report_the_violated_coordinate():
    lim = PtsdLimits(pan_min=-0.5, pan_max=0.5, depth_max=0.25)
    assert lim.violation([0.1, 0.0, 0.0, 0.1]) == ""
    assert "pan" in lim.violation([0.6, 0.0, 0.0, 0.1])
    msg = lim.violation([0.0, 0.0, 0.0, 0.26])
    assert "depth" in msg and "260.0 mm" in msg
    assert "finite" in lim.violation([np.nan, 0, 0, 0.1])
