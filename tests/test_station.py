"""The simulated station: port names (the contract of docs/architecture.md), holding still, the camera."""

import numpy as np
import pytest

from lapclip.diagrams.scenario import X_WP, LoadScenario
from lapclip.diagrams.station import HoldStill, MakeStation, StationPortNames
from lapclip.systems.types import CLASS_RENDER_LABEL_OFFSET, render_labels_to_classes

EXPECTED_OUTPUTS = ["panda.position_measured", "panda.velocity_estimated", "panda.state_estimated",
                    "panda.torque_external", "camera.point_cloud", "camera.X_WC"]
SIM_ONLY_OUTPUTS = ["camera.label_image", "camera.depth_image", "query_object", "body_poses"]


@pytest.fixture(scope="module")
def station():
    scenario = LoadScenario(scenario_name="Sim", data="{camera: {render_scale: 0.5}}")
    diagram, parts = MakeStation(scenario, return_parts=True)
    simulator, context = HoldStill(diagram, scenario, 0.5)
    return scenario, diagram, parts, simulator, context


def test_port_names_are_the_contract(station):
    _, diagram, *_ = station
    inputs, outputs = StationPortNames(diagram)
    assert inputs == ["panda.position", "clips.placed"]   # clips.placed: sim only (placed clip bodies)
    assert outputs == EXPECTED_OUTPUTS + SIM_ONLY_OUTPUTS


def test_holds_position_within_1_mrad(station):
    scenario, diagram, _, simulator, context = station
    q = diagram.GetOutputPort("panda.position_measured").Eval(context)
    v = diagram.GetOutputPort("panda.velocity_estimated").Eval(context)
    x = diagram.GetOutputPort("panda.state_estimated").Eval(context)
    assert context.get_time() == pytest.approx(0.5)
    assert np.max(np.abs(q - scenario.robot.q_home)) < 1e-3
    assert np.max(np.abs(v)) < 1e-2
    np.testing.assert_array_equal(x[:7], q)
    np.testing.assert_array_equal(diagram.GetOutputPort("panda.torque_external").Eval(context), np.zeros(7))


def test_follows_a_commanded_step(station):
    scenario, diagram, *_ = station
    from pydrake.systems.analysis import Simulator

    simulator = Simulator(diagram)
    context = simulator.get_mutable_context()
    q_cmd = np.asarray(scenario.robot.q_home) + np.array([0.05, 0, 0, 0, 0, 0, 0])
    diagram.GetInputPort("panda.position").FixValue(context, q_cmd)
    simulator.AdvanceTo(1.5)
    q = diagram.GetOutputPort("panda.position_measured").Eval(context)
    assert abs(q[0] - q_cmd[0]) < 5e-3


def _follow(scenario, q_cmd, t_s):
    from pydrake.systems.analysis import Simulator

    diagram = MakeStation(scenario)
    simulator = Simulator(diagram)
    context = simulator.get_mutable_context()
    diagram.GetInputPort("panda.position").FixValue(context, q_cmd)
    simulator.AdvanceTo(t_s)
    return context.num_continuous_states(), diagram.GetOutputPort("panda.state_estimated").Eval(context)


def test_the_joint_loop_is_inverse_dynamics_of_pd_without_continuous_state():
    """With ki 0 the stand-in for the arm's joint loop is built from primitives (no PID integral, so no
    continuous state to integrate): it follows a command as Drake's InverseDynamicsController with the same
    gains does (ki 1e-300 takes that path), and its plant outlives the garbage collector."""
    import copy
    import gc

    scenario = LoadScenario(scenario_name="Sim", data="{camera: {render_scale: 0.25}}")
    q_cmd = np.asarray(scenario.robot.q_home) + np.array([0.05, -0.03, 0.0, 0.04, 0.0, 0.02, -0.05])
    gc.collect()
    n_pd, x_pd = _follow(scenario, q_cmd, 0.3)
    with_integral = copy.deepcopy(scenario)
    with_integral.robot.ki = 1e-300
    n_pid, x_pid = _follow(with_integral, q_cmd, 0.3)
    assert (n_pd, n_pid) == (0, 7)
    assert np.max(np.abs(x_pd - x_pid)) < 1e-9
    assert np.max(np.abs(x_pd[:7] - q_cmd)) < 0.02 < np.max(np.abs(x_pd[:7] - scenario.robot.q_home))


def test_camera_cloud_lies_on_the_phantom_bench(station):
    scenario, diagram, parts, _, context = station
    cloud = diagram.GetOutputPort("camera.point_cloud").Eval(context)
    X_WC = diagram.GetOutputPort("camera.X_WC").Eval(context)
    assert cloud.size() > 10000
    p_C = cloud.xyzs().T
    assert np.all(np.isfinite(p_C))
    p_W = X_WC.multiply(p_C.T).T
    # Points near the phantom exist, and nothing lies below the table top.
    p_P = X_WP(scenario).inverse().multiply(p_W.T).T
    near = np.linalg.norm(p_P[:, :2] - [0.05, 0.0], axis=1) < 0.1
    assert near.sum() > 1000
    assert np.percentile(p_W[:, 2], 1) > -0.01
    # Range about 1.3 m, as the bench's Zivid.
    assert 1.1 < np.median(np.linalg.norm(p_C[near], axis=1)) < 1.5


def test_label_image_shows_the_phantom_classes(station):
    _, diagram, _, _, context = station
    labels = render_labels_to_classes(diagram.GetOutputPort("camera.label_image").Eval(context).data)
    present = set(np.unique(labels).tolist())
    assert {0, 3, 5, 6} <= present  # background, gallbladder, duct, artery
    raw = diagram.GetOutputPort("camera.label_image").Eval(context).data
    assert np.any(raw == CLASS_RENDER_LABEL_OFFSET + 5)


def test_placed_clips_become_bodies_the_camera_sees(station):
    """A clip placed through clips.placed appears in the depth image; unplaced ones stay parked."""
    from pydrake.math import RigidTransform

    from lapclip.systems.pointcloud.camera import camera_pose
    from lapclip.systems.types import PlacedClip

    scenario, diagram, _, _, context = station
    ctx = context.Clone()
    depth0 = np.array(diagram.GetOutputPort("camera.depth_image").Eval(ctx).data, copy=True)
    # A clip hovering 2 cm in front of the camera's look-at point, facing the camera.
    X_WC = camera_pose(scenario.camera)
    p = X_WC.translation() + 0.6 * (np.asarray(scenario.camera.look_at) - X_WC.translation())
    diagram.GetInputPort("clips.placed").FixValue(
        ctx, (PlacedClip(vessel="cystic_duct", index=0, t_s=0.0, X_WT=RigidTransform(X_WC.rotation(), p)),))
    depth1 = np.array(diagram.GetOutputPort("camera.depth_image").Eval(ctx).data, copy=True)
    far = 1e3  # no return (inf) counts as far away
    changed = np.abs(np.nan_to_num(depth1, posinf=far) - np.nan_to_num(depth0, posinf=far)) > 0.05
    assert changed.sum() > 20


def test_the_plant_has_no_collision_geometry_but_every_visual(station):
    # Contact is off: without collision geometry the plant asks SceneGraph for no contact query at its steps.
    from pydrake.multibody.plant import AddMultibodyPlantSceneGraph
    from pydrake.multibody.tree import BodyIndex
    from pydrake.systems.framework import DiagramBuilder

    from lapclip.models.robot import AddPandaWithTool

    _, _, parts, _, _ = station
    assert parts.plant.num_collision_geometries() == 0
    builder = DiagramBuilder()
    full, _ = AddMultibodyPlantSceneGraph(builder, 0.0)
    AddPandaWithTool(full)
    assert full.num_collision_geometries() > 0
    for i in range(1, full.num_bodies()):  # the same visuals on every body of the robot and the tool
        body = full.get_body(BodyIndex(i))
        instance = parts.plant.GetModelInstanceByName(full.GetModelInstanceName(body.model_instance()))
        mine = parts.plant.GetBodyByName(body.name(), instance)
        assert len(full.GetVisualGeometriesForBody(body)) == len(parts.plant.GetVisualGeometriesForBody(mine))
