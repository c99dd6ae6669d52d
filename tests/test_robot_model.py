"""The Panda + clip applier model: kinematics, limits, tool frames, load time, generated URDF."""

import time

import numpy as np
import pytest
from pydrake.multibody.parsing import Parser
from pydrake.multibody.plant import MultibodyPlant
from pydrake.multibody.tree import JointIndex

from lapclip.models.robot import JOINT_NAMES, Q_HOME, AddPandaWithTool, MakePandaPlant, PandaLimits
from lapclip.models.robot.build_urdf import URDF_PATH, make_urdf


@pytest.fixture(scope="module")
def panda():
    plant, panda, tool = MakePandaPlant()
    return plant, plant.CreateDefaultContext()


def test_committed_urdf_matches_its_generator():
    assert URDF_PATH.read_text() == make_urdf(), "run python -m lapclip.models.robot.build_urdf"


def test_flange_at_zero_configuration(panda):
    plant, context = panda
    plant.SetPositions(context, np.zeros(7))
    X_WF = plant.CalcRelativeTransform(context, plant.world_frame(), plant.GetFrameByName("panda_link8"))
    np.testing.assert_allclose(X_WF.translation(), [0.088, 0.0, 0.926], atol=1e-9)
    # At q = 0 the flange z axis points down (the DH table's last two alphas).
    np.testing.assert_allclose(X_WF.rotation().matrix()[:, 2], [0, 0, -1], atol=1e-9)


def test_limits_equal_the_published_table(panda):
    plant, _ = panda
    limits = PandaLimits()
    np.testing.assert_array_equal(plant.GetPositionLowerLimits(), limits.q_min)
    np.testing.assert_array_equal(plant.GetPositionUpperLimits(), limits.q_max)
    np.testing.assert_array_equal(plant.GetVelocityUpperLimits(), limits.v_max)
    np.testing.assert_array_equal(plant.GetAccelerationUpperLimits(), limits.a_max)
    np.testing.assert_array_equal(plant.GetEffortUpperLimits(), limits.tau_max)
    np.testing.assert_allclose(limits.v_max, [2.175] * 4 + [2.61] * 3)
    np.testing.assert_allclose(limits.q_min[3], -3.0718)
    assert plant.num_actuators() == 7
    names = [plant.get_joint(JointIndex(i)).name() for i in range(plant.num_joints())]
    assert all(name in names for name in JOINT_NAMES)


def test_tool_frames_and_shaft_perpendicular_to_flange(panda):
    plant, context = panda
    plant.SetPositions(context, Q_HOME)
    F = plant.GetFrameByName("panda_link8")
    T = plant.GetFrameByName("clip_tip")
    S = plant.GetFrameByName("clip_shaft")
    X_FT = plant.CalcRelativeTransform(context, F, T)
    X_FS = plant.CalcRelativeTransform(context, F, S)
    shaft_F = X_FT.rotation().matrix()[:, 2]
    assert abs(shaft_F @ [0, 0, 1]) < 1e-12  # perpendicular to the flange axis
    np.testing.assert_allclose(shaft_F, X_FS.rotation().matrix()[:, 2], atol=1e-12)
    # The tip lies on the shaft axis, beyond the shaft frame, at the jaw centre.
    d = X_FT.translation() - X_FS.translation()
    np.testing.assert_allclose(np.cross(d, shaft_F), 0, atol=1e-12)
    assert 0.005 < d @ shaft_F < 0.02
    # Shaft length ~0.33 m from the bracket to the jaws.
    assert 0.30 < X_FT.translation() @ shaft_F < 0.35


def test_home_pose_passes_through_the_sim_trocar(panda):
    plant, context = panda
    plant.SetPositions(context, Q_HOME)
    X_WT = plant.CalcRelativeTransform(context, plant.world_frame(), plant.GetFrameByName("clip_tip"))
    from lapclip.diagrams.scenario import X_WR, LoadScenario

    X = X_WR(LoadScenario(scenario_name="Sim"))
    z_R = X.rotation().matrix()[:, 2]
    shaft = X_WT.rotation().matrix()[:, 2]
    # Tip 5 cm inside the RCM, the shaft along the trocar's insertion direction.
    np.testing.assert_allclose(X_WT.translation(), X.translation() + 0.05 * z_R, atol=1e-4)
    np.testing.assert_allclose(shaft, z_R, atol=1e-3)
    limits = PandaLimits()
    assert np.all(Q_HOME > limits.q_min + 0.5) and np.all(Q_HOME < limits.q_max - 0.5)


def test_loads_fast_and_offline():
    start = time.perf_counter()
    plant = MultibodyPlant(0.001)
    AddPandaWithTool(plant, Parser(plant))
    plant.Finalize()
    assert time.perf_counter() - start < 1.0
    assert plant.num_positions() == 7
