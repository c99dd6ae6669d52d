"""Tool registration's pure functions: the shaft fit, the local target correction, the joint X_WC estimate."""

import dataclasses
import math

import numpy as np
import pytest
from pydrake.math import RigidTransform, RollPitchYaw, RotationMatrix

from lapclip.systems.calibration.check import ToolCheck, waypoint_plan
from lapclip.systems.calibration.config import CalibrationConfig
from lapclip.systems.calibration.estimate import estimate_camera_correction
from lapclip.systems.calibration.registration import (
    ShaftFit,
    ToolObservation,
    correct_target,
    fit_shaft,
    observe_tool,
    offset_at,
)
from lapclip.systems.types import Plan

R = 0.005


def _basis(u):
    a = np.array([1.0, 0, 0]) if abs(u[0]) < 0.9 else np.array([0, 1.0, 0])
    e1 = np.cross(u, a)
    e1 /= np.linalg.norm(e1)
    return e1, np.cross(u, e1)


def shaft_cloud(p_end, u, *, length=0.25, sigma=1e-4, seed=0, clutter=True):
    """Points (N, 3) in C of the camera-facing half of a 5 mm shaft ending at p_end, pointing along u, seen
    from C's origin with range noise ``sigma``, plus a clutter plane beside it."""
    rng = np.random.default_rng(seed)
    u = np.asarray(u, float) / np.linalg.norm(u)
    e1, e2 = _basis(u)
    s = np.arange(-length, 0.0, 0.001)
    th = np.linspace(0, 2 * np.pi, 64, endpoint=False)
    S, T = np.meshgrid(s, th, indexing="ij")
    n = np.cos(T)[..., None] * e1 + np.sin(T)[..., None] * e2
    p = np.asarray(p_end) + S[..., None] * u + R * n
    p, n = p.reshape(-1, 3), n.reshape(-1, 3)
    facing = np.einsum("ij,ij->i", n, p) < -0.15 * np.linalg.norm(p, axis=1)
    p = p[facing]
    p = p * (1 + sigma * rng.standard_normal(len(p)) / np.linalg.norm(p, axis=1))[:, None]
    if clutter:  # a surface 12 mm behind the shaft's first half
        g = np.arange(-0.03, 0.03, 0.0015)
        A, B = np.meshgrid(np.arange(-length / 2, 0, 0.0015), g, indexing="ij")
        view = p_end / np.linalg.norm(p_end)
        side = np.cross(u, view)
        side /= np.linalg.norm(side)
        plane = p_end + A[..., None] * u + B[..., None] * side + 0.012 * view
        p = np.concatenate((p, plane.reshape(-1, 3)))
    return p


def small_motion(rpy_deg, t_m) -> RigidTransform:
    return RigidTransform(RotationMatrix(RollPitchYaw(np.radians(rpy_deg))), np.asarray(t_m, float))


X_WC_TRUE = RigidTransform(RotationMatrix(RollPitchYaw(np.radians([-120, 0, 100]))), [1.5, 0.25, 0.95])


def view(X_WS_true: RigidTransform, X_WC_believed: RigidTransform, config, *, seed=0, request=1):
    """A ToolObservation of the true shaft X_WS seen by the true camera, predicted with the believed pose."""
    X_CS = X_WC_TRUE.inverse().multiply(X_WS_true)
    pts = shaft_cloud(X_CS.translation(), X_CS.rotation().matrix()[:, 2], seed=seed)
    return observe_tool(pts, X_WS_true, X_WC_believed, config, request=request)


def shaft_pose(p_W, pitch_deg, yaw_deg) -> RigidTransform:
    """A shaft frame at p_W whose z axis points down and tilted (pitch about W y, then yaw about W z)."""
    R = RotationMatrix.MakeZRotation(math.radians(yaw_deg)).multiply(
        RotationMatrix.MakeYRotation(math.radians(180 - pitch_deg)))
    return RigidTransform(R, p_W)


def test_fit_recovers_the_axis_through_noise_and_clutter():
    cfg = CalibrationConfig()
    u = np.array([0.3, 0.8, -0.5])
    u /= np.linalg.norm(u)
    p_end = np.array([0.02, -0.03, 1.3])
    pts = shaft_cloud(p_end, u, seed=1)
    # The prediction is 9 mm off across the shaft and tilted 0.4 deg.
    e1, e2 = _basis(u)
    u_pred = u + math.radians(0.4) * e2
    fit = fit_shaft(pts, p_end + 0.009 * e1, u_pred, tuple(cfg.shaft_stretch_m), cfg)
    assert fit.ok, fit.reason
    a, d = np.asarray(fit.point_C), np.asarray(fit.dir_C)
    off = (a - p_end) - ((a - p_end) @ u) * u
    assert np.linalg.norm(off) < 5e-5
    assert math.degrees(math.acos(min(1.0, abs(d @ u)))) < 0.02
    assert fit.rms_m < 2e-4


def test_fit_refuses_without_a_shaft():
    cfg = CalibrationConfig()
    fit = fit_shaft(np.random.default_rng(0).uniform(-0.1, 0.1, (500, 3)) + [0, 0, 1.3], [0, 0, 1.3],
                    [1, 0, 0], (-0.2, 0.0), cfg)
    assert not fit.ok and "points" in fit.reason
    obs = ToolObservation(fit=ShaftFit())
    X, fields = correct_target(RigidTransform([0.6, 0, 0.05]), obs, cfg, max_m=0.003)
    assert not fields["applied"] and "not corrected" in fields["reason"]
    with pytest.raises(ValueError, match="no shaft fit"):
        offset_at(obs, np.zeros(3), cfg)


@pytest.mark.parametrize("error", [dict(t=[0.001, 0, 0], rpy=[0, 0, 0]),
                                   dict(t=[0, -0.002, 0.001], rpy=[0.3, -0.2, 0])])
def test_local_correction_cancels_the_camera_error_near_the_tool(error):
    """A target seen by the same camera 30 mm beyond the shaft's end is corrected to within 0.15 mm across
    the shaft (the rotation times the distance remains; the motion along the shaft is not observed)."""
    cfg = CalibrationConfig()
    X_WS = shaft_pose([0.6, 0.0, 0.09], 12.7, 20)
    u_W = X_WS.rotation().matrix()[:, 2]
    p_target = X_WS.translation() + 0.03 * u_W
    # Believed pose: the true one, off by the calibration error (position in W, rotation about C's axes).
    X_b = RigidTransform(X_WC_TRUE.rotation().multiply(RotationMatrix(RollPitchYaw(np.radians(error["rpy"])))),
                         X_WC_TRUE.translation() + error["t"])
    obs = view(X_WS, X_b, cfg)
    assert obs.ok, obs.reason
    perceived = X_b.multiply(X_WC_TRUE.inverse().multiply(p_target))
    X, fields = correct_target(RigidTransform(perceived), obs, cfg, max_m=0.02)
    assert fields["applied"]
    err = X.translation() - p_target
    across = err - (err @ u_W) * u_W
    assert np.linalg.norm(across) < 1.5e-4, across
    assert np.linalg.norm(perceived - p_target) > 5e-4  # there was something to correct
    # The same change refused above a bound, with the reason.
    _, refused = correct_target(RigidTransform(perceived), obs, cfg, max_m=1e-4)
    assert not refused["applied"] and "refused" in refused["reason"]


def test_views_in_several_directions_recover_the_camera_correction():
    cfg = CalibrationConfig()
    D = small_motion([0.2, -0.15, 0.1], [0.0015, -0.001, 0.002])  # true C <- believed C
    X_b = X_WC_TRUE.multiply(D)
    views = [view(shaft_pose([0.62, 0.0, 0.12], p, y), X_b, cfg, seed=k)
             for k, (p, y) in enumerate([(12, 0), (30, 60), (25, -70), (5, 150)])]
    est = estimate_camera_correction(views, X_b, cfg)
    assert est.ok, est.reason
    p_C = X_WC_TRUE.inverse().multiply(np.array([0.62, 0.0, 0.12]))  # the workspace, where the error matters
    assert np.linalg.norm(est.X_WC.multiply(p_C) - X_WC_TRUE.multiply(p_C)) < 2e-4
    angle = X_WC_TRUE.rotation().inverse().multiply(est.X_WC.rotation()).ToAngleAxis().angle()
    assert math.degrees(angle) < 0.05
    assert all(est.observed)


def test_one_view_cannot_observe_all_directions_and_says_so():
    cfg = CalibrationConfig()
    X_b = X_WC_TRUE.multiply(small_motion([0.1, 0, 0], [0.001, 0, 0]))
    est = estimate_camera_correction([view(shaft_pose([0.62, 0, 0.12], 12, 0), X_b, cfg)], X_b, cfg)
    assert not est.ok and "of 6 directions" in est.reason and "other directions" in est.reason
    assert not all(est.observed)
    none = estimate_camera_correction([], X_b, cfg)
    assert not none.ok and none.reason == "no view of the shaft"


def _plan():
    t = np.arange(7, dtype=float)
    phase = np.array(["approach", "approach", "align", "align", "insert", "insert", "insert"], dtype=object)
    return Plan(plan_id="p1", vessel="cystic_duct", index=0, X_WT_target=RigidTransform(), t_s=t,
                q=np.tile(t[:, None], (1, 7)), p_WT=np.zeros((7, 3)), R_WT=np.tile(np.eye(3), (7, 1, 1)),
                phase=phase, t_insert_end_s=6.0, duration_s=6.0, ok=True, reason="")


def test_waypoint_plan_stops_where_the_insertion_starts():
    w = waypoint_plan(_plan())
    assert w.plan_id == "p1/waypoint" and len(w.t_s) == 5 and w.duration_s == 4.0
    assert list(w.phase) == ["approach", "approach", "align", "align", "align"]
    assert waypoint_plan(dataclasses.replace(_plan(), phase=np.array(["retract"] * 7, dtype=object))) is None
    assert ToolCheck(CalibrationConfig(final_check=False)).waypoint_plan(_plan()) is None


def test_config_validation_names_the_field():
    with pytest.raises(ValueError, match="calibration.shaft_stretch_m"):
        CalibrationConfig(shaft_stretch_m=[0.0, -0.1]).validate()
    with pytest.raises(ValueError, match="calibration.max_final_correction_m"):
        CalibrationConfig(max_final_correction_m=0.0).validate()


TROCAR_W = np.array([0.64, 0.0, 0.24])


def through_trocar(pitch_deg, yaw_deg, depth=0.17) -> RigidTransform:
    """A shaft frame whose axis passes through the trocar, its end ``depth`` m beyond it (a procedure's pose)."""
    X = shaft_pose([0, 0, 0], pitch_deg, yaw_deg)
    return RigidTransform(X.rotation(), TROCAR_W + depth * X.rotation().matrix()[:, 2])


def across_error(X_WC_est: RigidTransform, X_WS: RigidTransform, reach=0.0345) -> float:
    """How far the estimate places a point ``reach`` beyond the shaft frame (a clip target) from the truth,
    across that shaft, m (what the clip's lateral error sees)."""
    u = X_WS.rotation().matrix()[:, 2]
    p = X_WS.translation() + reach * u
    e = X_WC_est.multiply(X_WC_TRUE.inverse().multiply(p)) - p
    return float(np.linalg.norm(e - (e @ u) * u))


def component_errors(est, X_WC_believed):
    """(6,) the estimate's error per component of xi (rotation rad about C's axes, translation m at the centre
    of the seen stretches along them), against the truth."""
    R_err = X_WC_TRUE.rotation().inverse().multiply(est.X_WC.rotation())
    aa = R_err.ToAngleAxis()
    c = np.asarray(est.centre_C)
    t = X_WC_TRUE.rotation().inverse().multiply(est.X_WC.multiply(c) - X_WC_TRUE.multiply(c))
    return np.concatenate((aa.angle() * aa.axis(), t))


# The shaft's directions through the trocar over a procedure: the home pose, then towards the targets on the
# duct and the artery (a cone of about 8 deg).
PROCEDURE = [(12.7, 0), (15, 20), (14, 25), (16, -15), (10, -20), (18, 5)]


def test_successive_procedure_views_correct_targets_in_other_directions():
    """Views of a procedure (all through the trocar, directions within ~8 deg) with 2 mm + 0.5 deg of error:
    the joint estimate places targets of shaft directions it has not seen to < 0.2 mm across the shaft; the
    directions it reports as observed are within 0.2 mm / 0.05 deg; the first view alone already corrects
    its own target (the tilt, not only the offset)."""
    cfg = CalibrationConfig()
    D = small_motion([0.5, 0, 0], [0, 0, 0])
    X_b = RigidTransform(X_WC_TRUE.rotation().multiply(D.rotation()), X_WC_TRUE.translation() + [0, 0.002, 0])
    views = [view(through_trocar(p, y), X_b, cfg, seed=k) for k, (p, y) in enumerate(PROCEDURE)]
    assert all(v.ok for v in views), [v.reason for v in views]
    first = estimate_camera_correction(views[:1], X_b, cfg)
    assert not first.ok and first.n_observed == 4
    assert across_error(X_b, through_trocar(*PROCEDURE[0])) > 5e-3  # what there was to correct
    assert across_error(first.X_WC, through_trocar(*PROCEDURE[0])) < 2e-4
    est = estimate_camera_correction(views, X_b, cfg)
    assert est.n_views == len(PROCEDURE) and est.n_rejected == 0 and est.residual_m < 1e-4
    for pitch, yaw in [(13, 10), (17, -5), (11, 15), (15, -25)]:  # directions not among the views
        assert across_error(est.X_WC, through_trocar(pitch, yaw)) < 2e-4, (pitch, yaw)
    err = component_errors(est, X_b)
    limits = np.array([math.radians(0.05)] * 3 + [2e-4] * 3)
    observed = np.asarray(est.observed)
    assert observed.any()
    assert np.all(np.abs(err[observed]) <= limits[observed]), (err, est.observed)
    d = est.to_dict(X_b)
    assert d["n_views"] == len(PROCEDURE) and d["move_at_tool_mm"] > 5 and 0.3 < d["angle_deg"] < 0.7


def test_a_view_of_something_else_is_left_out():
    """A view whose measured axis is 2 mm off the others' consensus (a fit to tissue beside the shaft) is left
    out; the estimate from the others holds."""
    cfg = CalibrationConfig()
    X_b = X_WC_TRUE.multiply(small_motion([0.2, -0.1, 0.1], [0.001, 0.0, -0.001]))
    views = [view(through_trocar(p, y), X_b, cfg, seed=k) for k, (p, y) in enumerate(PROCEDURE)]
    bad = views[2]
    shifted = dataclasses.replace(bad.fit, point_C=tuple(np.asarray(bad.fit.point_C) + [0.002, 0.0, 0.0]))
    views[2] = dataclasses.replace(bad, fit=shifted)
    est = estimate_camera_correction(views, X_b, cfg)
    assert est.n_rejected == 1 and est.n_views == len(PROCEDURE) - 1
    assert est.max_view_residual_m < cfg.max_view_residual_m
    assert across_error(est.X_WC, through_trocar(13, 10)) < 2e-4


def test_parallel_views_cannot_observe_along_the_shaft_and_say_so():
    cfg = CalibrationConfig()
    X_b = X_WC_TRUE.multiply(small_motion([0.1, 0, 0], [0.001, 0, 0]))
    views = [view(shaft_pose(p, 12.7, 0), X_b, cfg, seed=k)
             for k, p in enumerate(([0.62, 0, 0.12], [0.62, 0.03, 0.12], [0.60, -0.03, 0.13]))]
    est = estimate_camera_correction(views, X_b, cfg)
    # Along the shaft is never observed; the roll about it only through the lines' 30 mm spread.
    assert not est.ok and est.n_observed < 6 and not all(est.observed[3:])
    assert f"observe {est.n_observed} of 6 directions (not: " in est.reason
    assert "views with the shaft in other directions are needed" in est.reason
    # Where the lines are, the estimate still holds: a target beyond the middle shaft's end.
    assert across_error(est.X_WC, shaft_pose([0.62, 0, 0.12], 12.7, 0)) < 2e-4
