"""The ToolRegistration LeafSystem: registers on each capture request, from its ports alone."""

import numpy as np
from pydrake.math import RigidTransform, RotationMatrix
from pydrake.perception import BaseField, Fields, PointCloud
from pydrake.systems.analysis import Simulator
from test_calibration_registration import X_WC_TRUE, shaft_cloud

from lapclip.models.robot import Q_HOME, MakePandaPlant
from lapclip.systems.calibration.config import CalibrationConfig
from lapclip.systems.calibration.system import ToolRegistration, observation_status


def test_registers_each_capture_request_from_the_ports_alone():
    system = ToolRegistration(MakePandaPlant()[0], CalibrationConfig())
    q = np.asarray(Q_HOME, float)
    X_WS = system.X_WS(q)
    X_CS = X_WC_TRUE.inverse().multiply(X_WS)
    pts = shaft_cloud(X_CS.translation(), X_CS.rotation().matrix()[:, 2], seed=3)
    cloud = PointCloud(len(pts), Fields(BaseField.kXYZs))
    cloud.mutable_xyzs()[:] = pts.T.astype(np.float32)
    X_b = RigidTransform(RotationMatrix(), [0.0, 0.001, 0.0]).multiply(X_WC_TRUE)  # believed: 1 mm off in W y
    sim = Simulator(system)
    ctx = sim.get_mutable_context()
    system.GetInputPort("point_cloud").FixValue(ctx, cloud)
    system.GetInputPort("panda.position_measured").FixValue(ctx, q)
    system.GetInputPort("X_WC").FixValue(ctx, X_b)
    request = system.GetInputPort("capture_request").FixValue(ctx, 0)
    sim.AdvanceTo(0.02)
    assert system.GetOutputPort("observation").Eval(ctx).request == 0
    assert system.GetOutputPort("status").Eval(ctx) == "waiting for a capture request"
    request.GetMutableData().set_value(1)
    sim.AdvanceTo(0.04)
    obs = system.GetOutputPort("observation").Eval(ctx)
    assert obs.request == 1 and obs.ok, obs.reason
    assert observation_status(obs).startswith("capture 1: shaft ")
    # The shaft is seen 1 mm off along W y (believed minus true), across the shaft.
    u = X_WS.rotation().matrix()[:, 2]
    from lapclip.systems.calibration.registration import offset_at

    d = offset_at(obs, X_WS.translation(), CalibrationConfig())
    expected = np.array([0, 0.001, 0]) - (np.array([0, 0.001, 0]) @ u) * u
    assert np.linalg.norm(d - expected) < 5e-5
    # One view: the joint estimate of X_WC says what it cannot observe; the corrected pose puts the shaft where
    # it is across the shaft (along it, where one view cannot see, it stays as believed), and the request
    # goes on to the point-cloud source.
    corr = system.GetOutputPort("correction").Eval(ctx)
    assert not corr.ok and "of 6 directions" in corr.reason and corr.n_views == 1
    X_new = system.GetOutputPort("X_WC").Eval(ctx)
    e = X_new.multiply(X_WC_TRUE.inverse().multiply(X_WS.translation())) - X_WS.translation()
    assert np.linalg.norm(e - (e @ u) * u) < 5e-5
    assert abs(e @ u - 0.001 * u[1]) < 5e-5
    assert "camera corrected" in system.GetOutputPort("status").Eval(ctx)
    assert system.GetOutputPort("capture_request").Eval(ctx) == 1
    # The next capture is predicted with the corrected pose: what remains is along the shaft only.
    request.GetMutableData().set_value(2)
    sim.AdvanceTo(0.06)
    again = system.GetOutputPort("observation").Eval(ctx)
    assert again.request == 2 and np.linalg.norm(offset_at(again, X_WS.translation(), CalibrationConfig())) < 5e-5


def test_successive_captures_accumulate_into_one_estimate():
    """Each capture's view joins the views before: after the first the pose is corrected across the shaft
    and in its tilt; after captures with the shaft turned, the joint estimate places a point beyond a shaft
    pose it has not seen to < 0.2 mm."""
    from pydrake.math import RollPitchYaw

    system = ToolRegistration(MakePandaPlant()[0], CalibrationConfig())
    X_b = RigidTransform(X_WC_TRUE.rotation().multiply(RotationMatrix(RollPitchYaw(np.radians([0.3, -0.2, 0.1])))),
                         X_WC_TRUE.translation() + [0.001, -0.002, 0.0005])
    sim = Simulator(system)
    ctx = sim.get_mutable_context()
    system.GetInputPort("X_WC").FixValue(ctx, X_b)
    request = system.GetInputPort("capture_request").FixValue(ctx, 0)
    home = np.asarray(Q_HOME, float)
    poses = [home] + [home + np.eye(7)[j] * d for j, d in ((0, 0.4), (3, 0.4), (4, 0.5))]

    def error_beyond(X_WC, q):  # a point 30 mm beyond the shaft's end, where the estimate places it
        X_WS = system.X_WS(q)
        p = X_WS.translation() + 0.03 * X_WS.rotation().matrix()[:, 2]
        return np.linalg.norm(X_WC.multiply(X_WC_TRUE.inverse().multiply(p)) - p), X_WS.rotation().matrix()[:, 2]

    for k, q in enumerate(poses[:3]):
        X_CS = X_WC_TRUE.inverse().multiply(system.X_WS(q))
        pts = shaft_cloud(X_CS.translation(), X_CS.rotation().matrix()[:, 2], seed=10 + k)
        cloud = PointCloud(len(pts), Fields(BaseField.kXYZs))
        cloud.mutable_xyzs()[:] = pts.T.astype(np.float32)
        system.GetInputPort("point_cloud").FixValue(ctx, cloud)
        system.GetInputPort("panda.position_measured").FixValue(ctx, q)
        request.GetMutableData().set_value(k + 1)
        sim.AdvanceTo(0.02 * (k + 1))
        corr = system.GetOutputPort("correction").Eval(ctx)
        obs = system.GetOutputPort("observation").Eval(ctx)
        assert obs.request == k + 1 and obs.camera is corr and corr.n_views == k + 1
        # The source gets the very capture that was registered.
        assert system.GetOutputPort("point_cloud").Eval(ctx).size() == len(pts)
        if k == 0:  # one view: across the shaft and its tilt, at its own target
            e, u = error_beyond(system.GetOutputPort("X_WC").Eval(ctx), q)
            before, _ = error_beyond(X_b, q)
            assert before > 2e-3
            X = system.GetOutputPort("X_WC").Eval(ctx)
            p = system.X_WS(q).translation() + 0.03 * u
            d = X.multiply(X_WC_TRUE.inverse().multiply(p)) - p
            assert np.linalg.norm(d - (d @ u) * u) < 2e-4
    assert corr.n_observed >= 5, corr.reason
    e, _ = error_beyond(system.GetOutputPort("X_WC").Eval(ctx), poses[3])
    assert e < 2e-4 < error_beyond(X_b, poses[3])[0]


def test_the_correction_at_each_target_reaches_the_events_and_the_report():
    """With correct_camera the approved target was placed with the corrected pose: the gate's hook records
    how far that moved it from the believed pose ("tool_correction"), and the report's clip fields carry it
    with the estimate's summary and the target."""
    from lapclip.diagrams.calibration import clip_corrections_mm
    from lapclip.systems.calibration.check import ToolCheck
    from lapclip.systems.calibration.estimate import CameraCorrection
    from lapclip.systems.calibration.registration import ToolObservation
    from lapclip.systems.types import ClipRecord, ClipTarget, GateEvent

    X_b = RigidTransform(RotationMatrix(), [0.0, 0.001, 0.0]).multiply(X_WC_TRUE)
    corr = CameraCorrection(X_WC=X_WC_TRUE, X_WC_believed=X_b, n_views=3, n_observed=5, residual_m=2e-5,
                            centre_C=tuple(X_WC_TRUE.inverse().multiply(np.array([0.62, 0.0, 0.12]))))
    obs = ToolObservation(request=4, camera=corr, X_WC_used=X_WC_TRUE)
    p = np.array([0.6, 0.01, 0.05])
    target = ClipTarget(vessel="cystic_duct", index=1, fraction=0.5, p_W=p, X_WT=RigidTransform(p), found=True)
    events = []
    check = ToolCheck(CalibrationConfig())
    X = check.before_planning(target, obs, 4, lambda kind, **f: events.append(
        GateEvent(t=1.0, type=kind, vessel="cystic_duct", index=1, **f)))
    assert X is target.X_WT and [e.type for e in events] == ["tool_correction"]
    assert np.allclose(events[0].correction_mm, [0.0, -1.0, 0.0], atol=1e-6)  # the believed pose was 1 mm off
    assert "from 3 views" in events[0].note and "5 of 6 directions observed" in events[0].note
    check.before_planning(target, obs, 5, lambda kind, **f: events.append(kind))  # another capture's target
    assert len(events) == 1
    # The operator reviews the insertion with both corrections.
    from test_calibration_registration import _plan

    events.append(GateEvent(t=2.0, type="final_check", vessel="cystic_duct", index=1, ok=True, reason="",
                            correction_mm=(0.01, 0.0, 0.0), change_mm=0.01))
    text = check.annotate(_plan(), events).verification["final_check"]
    assert text.startswith("last-millimetre check: target moved 0.01 mm; camera pose corrected from 3 views")
    fields = clip_corrections_mm(events, ClipRecord(vessel="cystic_duct", index=1, target=target))
    assert fields["target_correction_mm"] == list(events[0].correction_mm)
    assert fields["camera_correction"] == events[0].note and fields["target_W_mm"] == [600.0, 10.0, 50.0]
