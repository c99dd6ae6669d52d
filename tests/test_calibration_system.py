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
    # One view: the joint estimate of X_WC refuses and names what it cannot observe; the corrected pose is the
    # believed one moved back across the shaft, and the request goes on to the point-cloud source.
    corr = system.GetOutputPort("correction").Eval(ctx)
    assert not corr.ok and "of 6 directions" in corr.reason
    X_new = system.GetOutputPort("X_WC").Eval(ctx)
    assert np.linalg.norm(X_new.translation() - (X_b.translation() - expected)) < 5e-5
    assert system.GetOutputPort("capture_request").Eval(ctx) == 1
    # The next capture is predicted with the corrected pose: what remains is along the shaft only.
    request.GetMutableData().set_value(2)
    sim.AdvanceTo(0.06)
    again = system.GetOutputPort("observation").Eval(ctx)
    assert again.request == 2 and np.linalg.norm(offset_at(again, X_WS.translation(), CalibrationConfig())) < 5e-5
