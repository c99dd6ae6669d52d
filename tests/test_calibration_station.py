"""Tool registration on rendered captures of the simulated bench (the shaft as the camera sees it, with its
noise): the offset of a wrong camera pose recovered near the tool, and X_WC from views in several directions."""

import math

import numpy as np
import pytest

from lapclip.diagrams.scenario import X_WR, LoadScenario
from lapclip.diagrams.station import MakeStation
from lapclip.models.robot import MakePandaPlant
from lapclip.systems.calibration.config import CalibrationConfig
from lapclip.systems.calibration.estimate import estimate_camera_correction
from lapclip.systems.calibration.registration import correct_target, observe_tool

ERROR = {"position_m": [0.001, -0.0005, 0.0008], "rpy_deg": [0.15, -0.1, 0.05]}


@pytest.fixture(scope="module")
def bench():
    scenario = LoadScenario(data="{camera: {calibration_error: " + str(ERROR).replace("'", "") + "}}")
    station, parts = MakeStation(scenario, return_parts=True)
    context = station.CreateDefaultContext()
    station.GetInputPort("panda.position").FixValue(context, np.asarray(scenario.robot.q_home, float))
    plant, _, _ = MakePandaPlant()
    return scenario, station, parts, context, plant


def capture(bench, q, config, request=1):
    scenario, station, parts, context, plant = bench
    parts.plant.SetPositions(parts.plant.GetMyMutableContextFromRoot(context), parts.panda, q)
    pc = station.GetOutputPort("camera.point_cloud").Eval(context)
    X_WC_b = station.GetOutputPort("camera.X_WC").Eval(context)
    pc_ctx = plant.CreateDefaultContext()
    plant.SetPositions(pc_ctx, q)
    X_WS = plant.GetFrameByName("clip_shaft").CalcPoseInWorld(pc_ctx)
    obs = observe_tool(pc.xyzs().T, X_WS, X_WC_b, config, p_WR=X_WR(scenario).translation(), request=request)
    return obs, X_WS, X_WC_b


def poses(q_home):
    """The home pose and the arm turned so that the shaft points in other directions."""
    out = [np.asarray(q_home, float)]
    for j, d in ((0, 0.5), (1, 0.3), (3, 0.4), (4, 0.6)):
        q = out[0].copy()
        q[j] += d
        out.append(q)
    return out


def test_the_camera_sees_the_shaft_and_one_view_corrects_a_point_beside_it(bench):
    scenario, station, parts, context, plant = bench
    cfg = CalibrationConfig()
    obs, X_WS, X_WC_b = capture(bench, np.asarray(scenario.robot.q_home, float), cfg)
    assert obs.ok, obs.reason
    assert obs.fit.n_points > 300 and obs.fit.rms_m < 3e-4
    # A point 30 mm beyond the shaft's end, as the believed camera would place it, is corrected across
    # the shaft to within 0.2 mm.
    u = X_WS.rotation().matrix()[:, 2]
    p_true = X_WS.translation() + 0.03 * u
    perceived = X_WC_b.multiply(parts.X_WC.inverse().multiply(p_true))
    from pydrake.math import RigidTransform

    X, fields = correct_target(RigidTransform(perceived), obs, cfg, max_m=0.03)
    err = X.translation() - p_true
    across = err - (err @ u) * u
    assert fields["applied"] and np.linalg.norm(across) < 2e-4, (across, perceived - p_true)


def test_views_in_several_directions_recover_the_camera_pose(bench):
    scenario, station, parts, context, plant = bench
    cfg = CalibrationConfig()
    views = [capture(bench, q, cfg, request=k + 1)[0] for k, q in enumerate(poses(scenario.robot.q_home))]
    assert all(v.ok for v in views), [v.reason for v in views]
    X_WC_b = station.GetOutputPort("camera.X_WC").Eval(context)
    est = estimate_camera_correction(views, X_WC_b, cfg)
    # The error where it matters: how far a point of the workspace (the trocar) lands from the truth.
    p_C = parts.X_WC.inverse().multiply(X_WR(scenario).translation())
    err = np.linalg.norm(est.X_WC.multiply(p_C) - parts.X_WC.multiply(p_C))
    before = np.linalg.norm(X_WC_b.multiply(p_C) - parts.X_WC.multiply(p_C))
    angle = math.degrees(parts.X_WC.rotation().inverse().multiply(est.X_WC.rotation()).ToAngleAxis().angle())
    print(f"estimate error at the trocar {err * 1e3:.3f} mm (before {before * 1e3:.3f} mm), rotation "
          f"{angle:.4f} deg; observed {est.observed}; {1e3 * np.median([v.elapsed_s for v in views]):.1f} ms "
          "per capture")
    assert est.ok, est.reason
    assert err < 2e-4 and angle < 0.05
    # The home view alone cannot observe everything, and says so.
    alone = estimate_camera_correction(views[:1], X_WC_b, cfg)
    assert not alone.ok and "of 6 directions" in alone.reason
