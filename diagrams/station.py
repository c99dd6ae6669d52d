"""The station: the simulated bench (or, with hardware=True, the real arm's interface).

``MakeStation(scenario, meshcat=None, *, hardware=False)`` returns a Diagram whose ports are the
contract of docs/architecture.md, identical for both variants (plus the sim-only ports below), so everything
downstream is wired once:

- input ``panda.position`` (7, rad): joint position command.
- outputs ``panda.position_measured`` (7), ``panda.velocity_estimated`` (7), ``panda.state_estimated``
  (14), ``panda.torque_external`` (7; zeros in simulation), ``camera.point_cloud`` (Drake PointCloud in the
  camera frame C, with Zivid-like noise), ``camera.X_WC`` (RigidTransform);
- simulation-only input ``clips.placed`` (list of dicts with ``X_WT``: the ClipEvaluator's placed
  clips, shown as clip bodies the camera sees; unconnected: none);
- simulation-only ground truth: ``camera.label_image`` (class ids per pixel, uint8 in an ImageLabel16I
  image: see ``lapclip.systems.types.render_labels_to_classes``), ``camera.depth_image``,
  ``query_object`` (SceneGraph), ``body_poses`` (MultibodyPlant).

The simulated variant: a discrete MultibodyPlant (``scenario.plant_config``, Drake's MultibodyPlantConfig:
1 ms, lagged contact approximation; its step a discrete update, simultaneous with the controller's) with the
Panda (identified inertias), the clip applier welded to the flange, the table, the trocar marker at the
scenario's ``X_WR`` and the phantom (anchored SceneGraph geometry with per-class render labels); a depth
camera (RgbdSensor, headless VTK) with the bench's Zivid One+ M class intrinsics; and a stand-in for the
robot's own joint position loop (inverse dynamics, on a plant of only the robot and tool, of a PD on the
command with its velocity and acceleration by discrete derivatives fed forward: ``_add_joint_loop``;
``scenario.robot`` gains: stiff, critically damped at 150 rad/s; the references within the Panda's velocity
and acceleration limits and the position error within ``STAND_IN_MAX_ERROR_RAD``, so that a command that jumps
is followed at a bounded speed). Contact is switched off (the robot, tool and table load without collision
geometry, so the plant runs no contact query at its steps; the phantom's proximity geometry is filtered): the
clip applier meets soft tissue, which this rigid model cannot represent; clearance is checked geometrically by
the planner instead. With a Meshcat, the scene is drawn as ``scenario.visualization`` (Drake's
VisualizationConfig) says. """

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from pydrake.common.value import AbstractValue
from pydrake.geometry import (
    ClippingRange,
    CollisionFilterDeclaration,
    ColorRenderCamera,
    DepthRange,
    DepthRenderCamera,
    GeometrySet,
    MakeRenderEngineVtk,
    RenderCameraCore,
    RenderEngineVtkParams,
    Role,
)
from pydrake.math import RigidTransform
from pydrake.multibody.parsing import Parser
from pydrake.multibody.plant import AddMultibodyPlant
from pydrake.systems.analysis import ApplySimulatorConfig, Simulator
from pydrake.systems.controllers import InverseDynamicsController
from pydrake.systems.framework import DiagramBuilder
from pydrake.systems.primitives import (
    Adder,
    ConstantValueSource,
    ConstantVectorSource,
    Demultiplexer,
    DiscreteDerivative,
    Gain,
    Multiplexer,
    Saturation,
    StateInterpolatorWithDiscreteDerivative,
)
from pydrake.systems.sensors import CameraInfo, RgbdSensor

from lapclip.diagrams.scenario import X_WP, X_WR, Scenario
from lapclip.models.robot import (
    TABLE_URL,
    TROCAR_URL,
    AddModelsFromUrl,
    AddPandaWithTool,
    ConfigurePackageMap,
    MakePandaPlant,
)
from lapclip.systems.pointcloud.camera import camera_pose, render_intrinsics
from lapclip.systems.pointcloud.depth_cloud import NoisyDepthToCloud

RENDERER = "vtk"


@dataclass
class StationParts:
    """Handles into a built station, for tests and the procedure diagram (not needed to use the ports)."""

    plant: object
    scene_graph: object
    panda: object
    tool: object
    camera_info: CameraInfo
    X_WC: RigidTransform
    phantom: object
    clip_source_id: object  # SceneGraph source for clips placed during a run (see procedure.PlaceClip)


# The stand-in's largest position error (rad): 150 rad/s critically damped, it asks at most 45 rad/s^2.
STAND_IN_MAX_ERROR_RAD = 0.002

def CameraInfoFromConfig(camera) -> CameraInfo:
    """CameraInfo at the camera's render resolution (render_scale scales the intrinsics)."""
    w, h, fx, fy, cx, cy = render_intrinsics(camera)
    return CameraInfo(width=int(w), height=int(h), focal_x=fx, focal_y=fy, center_x=cx, center_y=cy)


def CameraPose(scenario: Scenario) -> RigidTransform:
    """X_WC of the bench camera (the scenario's calibrated rpy_deg, else its look-at)."""
    return camera_pose(scenario.camera)


@dataclass
class _JointLoop:
    """The stand-in's ports: desired_state (14), desired_acceleration (7), estimated_state (the ports the
    plant's state feeds), torque (7)."""

    desired_state: object
    desired_acceleration: object
    estimated_state: tuple
    torque: object


def _add_joint_loop(builder, controller_plant, robot, n: int) -> _JointLoop:
    """Inverse dynamics of ``vd = a_ref + kp (q_ref - q) + kd (v_ref - v)``: with ``robot.ki`` 0 (the default)
    PD and feed-forward from primitives, so the diagram has no continuous state and the simulator integrates
    nothing between its discrete steps (Drake's InverseDynamicsController keeps a PID's integral as
    continuous state, which the error-controlled integrator then stepped at every 1 ms: about a tenth of the
    run's time); with an integral gain, InverseDynamicsController itself."""
    if robot.ki != 0.0:
        c = builder.AddNamedSystem("panda.controller", InverseDynamicsController(
            controller_plant, kp=[robot.kp] * n, ki=[robot.ki] * n, kd=[robot.kd] * n,
            has_reference_acceleration=True))
        return _JointLoop(c.get_input_port_desired_state(), c.get_input_port_desired_acceleration(),
                          (c.get_input_port_estimated_state(),), c.get_output_port_control())
    from pydrake.systems.controllers import InverseDynamics
    from pydrake.systems.primitives import MatrixGain

    minus = builder.AddNamedSystem("panda.minus_estimated_state", Gain(-1.0, 2 * n))
    error = builder.AddNamedSystem("panda.state_error", Adder(2, 2 * n))
    builder.Connect(minus.get_output_port(), error.get_input_port(1))
    gains = builder.AddNamedSystem("panda.pd", MatrixGain(np.hstack([robot.kp * np.eye(n), robot.kd * np.eye(n)])))
    builder.Connect(error.get_output_port(), gains.get_input_port())
    vd = builder.AddNamedSystem("panda.acceleration_command", Adder(2, n))
    builder.Connect(gains.get_output_port(), vd.get_input_port(0))
    dynamics = builder.AddNamedSystem("panda.controller", InverseDynamics(
        controller_plant, InverseDynamics.InverseDynamicsMode.kInverseDynamics))
    dynamics.plant = controller_plant  # (pydrake's InverseDynamics does not keep its plant alive; the diagram
    #                                     keeps its systems' Python objects, so this reference lives as long)
    builder.Connect(vd.get_output_port(), dynamics.get_input_port_desired_acceleration())
    return _JointLoop(error.get_input_port(0), vd.get_input_port(1),
                      (minus.get_input_port(), dynamics.get_input_port_estimated_state()),
                      dynamics.get_output_port_generalized_force())


def _add_camera(builder, scene_graph, scenario: Scenario, X_WC: RigidTransform):
    info = CameraInfoFromConfig(scenario.camera)
    core = RenderCameraCore(RENDERER, info, ClippingRange(0.05, 5.0), RigidTransform())
    depth_camera = DepthRenderCamera(core, DepthRange(scenario.camera.depth_min, scenario.camera.depth_max))
    color_camera = ColorRenderCamera(core, show_window=False)
    sensor = builder.AddNamedSystem("camera", RgbdSensor(
        parent_id=scene_graph.world_frame_id(), X_PB=X_WC, color_camera=color_camera,
        depth_camera=depth_camera))
    builder.Connect(scene_graph.get_query_output_port(), sensor.query_object_input_port())
    to_cloud = builder.AddNamedSystem("camera.to_cloud", NoisyDepthToCloud(
        info, scenario.camera.noise, seed=scenario.random_seed))
    builder.Connect(sensor.depth_image_32F_output_port(), to_cloud.get_input_port())
    return sensor, to_cloud, info


def LoadScenarioPhantom(scenario: Scenario):
    """The scenario's phantom, with the bench items placed for this bench: the RCM ring around the
    scenario's trocar point, the grasper, and no clips yet (the procedure places its own)."""
    from lapclip.models.phantom.builder import add_bench_items, build_phantom
    from lapclip.models.phantom.config import PhantomBuilderConfig
    from lapclip.models.phantom.phantom import load_phantom

    p_PR = X_WP(scenario).inverse().multiply(X_WR(scenario).translation())
    config = PhantomBuilderConfig(trocar_p_P=[float(v) for v in p_PR])
    if scenario.phantom.directory:
        return add_bench_items(load_phantom(scenario.phantom.directory), seed=scenario.phantom.seed,
                               config=config, n_clips=0)
    return build_phantom(seed=scenario.phantom.seed, kind=scenario.phantom.kind, config=config, n_clips=0)


def _filter_all_collisions(scene_graph) -> None:
    inspector = scene_graph.model_inspector()
    ids = inspector.GetGeometryIds(GeometrySet(inspector.GetAllGeometryIds()), Role.kProximity)
    scene_graph.collision_filter_manager().Apply(
        CollisionFilterDeclaration().ExcludeWithin(GeometrySet(list(ids))))


# Clip bodies a run can place (three per vessel).
MAX_PLACED_CLIPS = 6


def _add_clip_bodies(scene_graph, source_id) -> list:
    """Registers MAX_PLACED_CLIPS clip bodies (boxes, class background, grey) on their own frames."""
    from pydrake.geometry import (
        Box,
        GeometryFrame,
        GeometryInstance,
        IllustrationProperties,
        PerceptionProperties,
        RenderLabel,
        Rgba,
    )

    from lapclip.systems.clips.evaluate import CLIP_SIZE_M
    from lapclip.systems.types import BACKGROUND, CLASS_RENDER_LABEL_OFFSET

    frames = []
    for k in range(MAX_PLACED_CLIPS):
        frame_id = scene_graph.RegisterFrame(source_id, GeometryFrame(f"placed_clip_{k}"))
        gid = scene_graph.RegisterGeometry(source_id, frame_id,
                                           GeometryInstance(RigidTransform(), Box(*CLIP_SIZE_M), f"placed_clip_{k}"))
        perception = PerceptionProperties()
        perception.AddProperty("label", "id", RenderLabel(CLASS_RENDER_LABEL_OFFSET + BACKGROUND))
        perception.AddProperty("phong", "diffuse", Rgba(0.75, 0.75, 0.8, 1.0))
        scene_graph.AssignRole(source_id, gid, perception)
        illustration = IllustrationProperties()
        illustration.AddProperty("phong", "diffuse", Rgba(0.75, 0.75, 0.8, 1.0))
        scene_graph.AssignRole(source_id, gid, illustration)
        frames.append(frame_id)
    return frames


def MakeStation(scenario: Scenario, meshcat=None, *, hardware: bool = False, phantom=None,
                return_parts: bool = False, lcm=None):
    """Builds the station Diagram (see the module docstring for its ports).

    Args:
        scenario: the resolved Scenario.
        meshcat: a pydrake Meshcat to draw the scene in (simulation), or None.
        hardware: False for the simulated bench; True for the real arm's LCM interface.
        phantom: an already built/loaded Phantom to use instead of the scenario's.
        return_parts: also return StationParts (plant, scene graph, camera info, ...); None on hardware.
        lcm: the DrakeLcm of the hardware variant (default: the scenario's lcm_buses[hardware.lcm_bus]).
    """
    if hardware:
        from lapclip.diagrams.hardware import MakeHardwareStation

        diagram = MakeHardwareStation(scenario, lcm=lcm)
        return (diagram, None) if return_parts else diagram
    from lapclip.models.phantom.scene import AddPhantomGeometry

    builder = DiagramBuilder()
    plant, scene_graph = AddMultibodyPlant(scenario.plant_config, builder)
    parser = Parser(plant)
    ConfigurePackageMap(parser)
    # Without collision geometry: contact is off (below), and a plant that has none runs no contact query
    # at its 1 ms steps (a third of the station's step time before).
    panda, tool = AddPandaWithTool(plant, parser, collision=False)
    (table,) = AddModelsFromUrl(parser, TABLE_URL, collision=False)
    plant.WeldFrames(plant.world_frame(), plant.GetFrameByName("table", table))
    (trocar,) = AddModelsFromUrl(parser, TROCAR_URL, collision=False)
    plant.WeldFrames(plant.world_frame(), plant.GetFrameByName("trocar", trocar), X_WR(scenario))
    plant.Finalize()
    plant.SetDefaultPositions(panda, np.asarray(scenario.robot.q_home, float))

    if phantom is None:
        phantom = LoadScenarioPhantom(scenario)
    AddPhantomGeometry(scene_graph, phantom, X_WP(scenario))
    clip_source_id = scene_graph.RegisterSource("placed_clips")
    clip_frames = _add_clip_bodies(scene_graph, clip_source_id)
    _filter_all_collisions(scene_graph)
    scene_graph.AddRenderer(RENDERER, MakeRenderEngineVtk(RenderEngineVtkParams()))

    # The robot's joint controller stand-in: q command -> (q, v, a) desired -> inverse dynamics (stiff, like the
    # Panda's own 1 kHz joint position loop: the arm is where the command says, a STOP's brake included).
    controller_plant, _, _ = MakePandaPlant()
    n = 7
    dt = scenario.plant_config.time_step
    interpolator = builder.AddNamedSystem("panda.interpolator", StateInterpolatorWithDiscreteDerivative(
        n, dt, suppress_initial_transient=True))
    controller = _add_joint_loop(builder, controller_plant, scenario.robot, n)
    # The reference velocity and acceleration within the Panda's limits and the position error within
    # STAND_IN_MAX_ERROR_RAD: a command that jumps (which the real arm's rate limiting would smooth or refuse)
    # then brings the arm there at a bounded speed instead of torques the joints do not have.
    from lapclip.models.robot import PandaLimits
    lim = PandaLimits()
    desired = builder.AddNamedSystem("panda.desired_split", Demultiplexer([n, n]))
    builder.Connect(interpolator.get_output_port(), desired.get_input_port())
    measured = builder.AddNamedSystem("panda.measured_split", Demultiplexer([n, n]))
    builder.Connect(plant.get_state_output_port(panda), measured.get_input_port())
    minus_q = builder.AddNamedSystem("panda.minus_measured", Gain(-1.0, n))
    builder.Connect(measured.get_output_port(0), minus_q.get_input_port())
    error = builder.AddNamedSystem("panda.error", Adder(2, n))
    builder.Connect(desired.get_output_port(0), error.get_input_port(0))
    builder.Connect(minus_q.get_output_port(), error.get_input_port(1))
    error_limit = builder.AddNamedSystem("panda.error_limit", Saturation(
        np.full(n, -STAND_IN_MAX_ERROR_RAD), np.full(n, STAND_IN_MAX_ERROR_RAD)))
    builder.Connect(error.get_output_port(), error_limit.get_input_port())
    q_ref = builder.AddNamedSystem("panda.position_reference", Adder(2, n))
    builder.Connect(measured.get_output_port(0), q_ref.get_input_port(0))
    builder.Connect(error_limit.get_output_port(), q_ref.get_input_port(1))
    v_ref = builder.AddNamedSystem("panda.velocity_limit", Saturation(-lim.v_max, lim.v_max))
    builder.Connect(desired.get_output_port(1), v_ref.get_input_port())
    acceleration = builder.AddNamedSystem("panda.desired_acceleration", DiscreteDerivative(
        n, dt, suppress_initial_transient=True))
    builder.Connect(v_ref.get_output_port(), acceleration.get_input_port())
    a_ref = builder.AddNamedSystem("panda.acceleration_limit", Saturation(-lim.a_max, lim.a_max))
    builder.Connect(acceleration.get_output_port(), a_ref.get_input_port())
    builder.Connect(a_ref.get_output_port(), controller.desired_acceleration)
    state_ref = builder.AddNamedSystem("panda.desired_state", Multiplexer([n, n]))
    builder.Connect(q_ref.get_output_port(), state_ref.get_input_port(0))
    builder.Connect(v_ref.get_output_port(), state_ref.get_input_port(1))
    builder.Connect(state_ref.get_output_port(), controller.desired_state)
    for port in controller.estimated_state:
        builder.Connect(plant.get_state_output_port(panda), port)
    builder.Connect(controller.torque, plant.get_actuation_input_port(panda))
    demux = builder.AddNamedSystem("panda.demux", Demultiplexer([n, n]))
    builder.Connect(plant.get_state_output_port(panda), demux.get_input_port())
    builder.ExportInput(interpolator.get_input_port(), "panda.position")

    builder.ExportOutput(demux.get_output_port(0), "panda.position_measured")
    builder.ExportOutput(demux.get_output_port(1), "panda.velocity_estimated")
    builder.ExportOutput(plant.get_state_output_port(panda), "panda.state_estimated")
    zeros = builder.AddNamedSystem("panda.torque_external_zero", ConstantVectorSource(np.zeros(n)))
    builder.ExportOutput(zeros.get_output_port(), "panda.torque_external")

    X_WC = CameraPose(scenario)
    sensor, to_cloud, info = _add_camera(builder, scene_graph, scenario, X_WC)
    builder.ExportOutput(to_cloud.get_output_port(), "camera.point_cloud")
    # The pipeline is told the believed pose (the scenario's calibration_error applied); the camera
    # renders from the true one.
    from lapclip.systems.pointcloud.camera import believed_camera_pose
    pose = builder.AddNamedSystem("camera.pose", ConstantValueSource(AbstractValue.Make(
        believed_camera_pose(scenario.camera))))
    builder.ExportOutput(pose.get_output_port(), "camera.X_WC")
    builder.ExportOutput(sensor.label_image_output_port(), "camera.label_image")
    builder.ExportOutput(sensor.depth_image_32F_output_port(), "camera.depth_image")
    builder.ExportOutput(scene_graph.get_query_output_port(), "query_object")
    # Sim-only: the clips placed during a run (ClipEvaluator's placed_clips) become visible bodies.
    from lapclip.systems.clips.system import ClipPoses

    clip_poses = builder.AddNamedSystem("clips.poses", ClipPoses(clip_frames))
    builder.Connect(clip_poses.get_output_port(), scene_graph.get_source_pose_port(clip_source_id))
    builder.ExportInput(clip_poses.get_input_port(), "clips.placed")
    builder.ExportOutput(plant.get_body_poses_output_port(), "body_poses")

    if meshcat is not None:
        _add_visualization(builder, plant, scene_graph, scenario, meshcat)
    diagram = builder.Build()
    diagram.set_name("station")
    if return_parts:
        return diagram, StationParts(plant, scene_graph, panda, tool, info, X_WC, phantom, clip_source_id)
    return diagram


def _add_visualization(builder, plant, scene_graph, scenario: Scenario, meshcat) -> None:
    """Draws the station in ``meshcat`` as ``scenario.visualization`` says (ApplyVisualizationConfig), on the
    one LCM bus it names (memq://: in-process; memq://null: no LCM visualization messages at all)."""
    from pydrake.systems.lcm import ApplyLcmBusConfig
    from pydrake.visualization import ApplyVisualizationConfig

    config = scenario.visualization
    buses = ApplyLcmBusConfig({config.lcm_bus: scenario.lcm_buses[config.lcm_bus]}, builder)
    ApplyVisualizationConfig(config, builder, lcm_buses=buses, plant=plant, scene_graph=scene_graph,
                             meshcat=meshcat)


def StationPortNames(diagram) -> tuple[list[str], list[str]]:
    """(input names, output names) of a station diagram, for checks and docs."""
    inputs = [diagram.get_input_port(i).get_name() for i in range(diagram.num_input_ports())]
    outputs = [diagram.get_output_port(i).get_name() for i in range(diagram.num_output_ports())]
    return inputs, outputs


def HoldStill(station, scenario: Scenario, duration_s: float):
    """Simulates the station alone (``scenario.simulator_config``) with the command fixed at q_home; returns
    (simulator, context)."""
    simulator = Simulator(station)
    ApplySimulatorConfig(scenario.simulator_config, simulator)
    context = simulator.get_mutable_context()
    station.GetInputPort("panda.position").FixValue(context, np.asarray(scenario.robot.q_home, float))
    simulator.Initialize()
    simulator.AdvanceTo(duration_s)
    return simulator, context
