"""Parts of the procedure diagram's builder (diagrams/procedure.py): the shaft clearance query, the phantom-in-view
check, the STOP wiring and the live scene (docs/architecture.md, "The diagram", "The operator's station").
"""

from __future__ import annotations

import numpy as np

from lapclip.diagrams.scenario import X_WP, X_WR
from lapclip.systems.types import VESSELS


def make_scene_query(parts, scenario, hardware: bool):
    """The shaft clearance check scenario.planner.clearance names; simulation: the phantom meshes beside it."""
    from lapclip.systems.clips.clearance import ShaftClearance
    from lapclip.systems.rcm.cloud_clearance import scene_query_for

    truth = None if hardware or scenario.planner.clearance == "none" else ShaftClearance(parts.phantom, X_WP(scenario))
    return scene_query_for(scenario.planner, X_WR(scenario), truth=truth, hardware=hardware)


def check_phantom_in_view(phantom, scenario) -> None:
    """Raises ValueError when neither vessel's target region is in the simulated camera's view
    (in front of the camera, within its depth range and its image): such a run could only end in
    captures with "no spline"."""
    from lapclip.systems.pointcloud.camera import camera_pose, render_intrinsics

    X_CW = camera_pose(scenario.camera).inverse()
    w, h, fx, fy, cx, cy = render_intrinsics(scenario.camera, 1.0)
    X = X_WP(scenario)
    for vessel in VESSELS:
        line = phantom.vessels[vessel].centreline
        p_C = X_CW.multiply(X.multiply(np.asarray(line, float).T)).T
        z = p_C[:, 2]
        ok = (z > scenario.camera.depth_min) & (z < scenario.camera.depth_max)
        u = fx * p_C[:, 0] / np.where(ok, z, 1.0) + cx
        v = fy * p_C[:, 1] / np.where(ok, z, 1.0) + cy
        if np.any(ok & (u >= 0) & (u < w) & (v >= 0) & (v < h)):
            return
    raise ValueError("nothing of the phantom is in view of the camera (neither vessel projects into its "
                     f"image from camera.position {list(scenario.camera.position)}): check camera and "
                     "phantom.position")


# Meshcat's viewer camera: vertical field of view (deg), and the margin around what must be in view.
MESHCAT_FOV_DEG = 75.0
VIEW_MARGIN = 1.15


def view_points(phantom, scenario) -> np.ndarray:
    """(K, 3) points in W the live view must show: both target regions' centres (or the phantom's usual
    place), the trocar and 60 mm of shaft outside it (where every plan starts and every retraction ends)."""
    X = X_WP(scenario)
    if phantom is not None:
        targets = [X.multiply(np.asarray(c, float)) for c in phantom.target_centres.values()]
    else:
        targets = [X.translation() + [0.05, 0.0, 0.04]]
    X_R = X_WR(scenario)
    outside = X_R.translation() - 0.06 * X_R.rotation().matrix()[:, 2]  # R's +z points into the body
    return np.array([*targets, X_R.translation(), outside])


def look_at_phantom(meshcat, phantom, scenario) -> None:
    """Points the Meshcat camera, from the bench camera's side, at the target regions, the trocar and the
    shaft above it (view_points), all in view with a margin."""
    from lapclip.systems.pointcloud.camera import camera_pose

    pts = view_points(phantom, scenario)
    centre = 0.5 * (pts.min(axis=0) + pts.max(axis=0))
    radius = max(float(np.max(np.linalg.norm(pts - centre, axis=1))), 0.03) * VIEW_MARGIN
    distance = radius / np.sin(np.radians(0.5 * MESHCAT_FOV_DEG))
    d = camera_pose(scenario.camera).translation() - centre
    meshcat.SetCameraPose(centre + distance * d / np.linalg.norm(d), centre)


def AddLiveScene(builder, meshcat, scenario, *, station, segmenter, localizer, gate, hardware: bool):
    """The live Meshcat scene: MeshcatPerception (cloud, splines, targets, the current target, the running
    plan) and, on hardware, the arm and clip applier at their measured pose (the simulated station draws
    its own plant, which is the measurement there). Returns the MeshcatPerception."""
    from lapclip.systems.viz.system import MeshcatPerception

    drawing = builder.AddNamedSystem("meshcat_perception", MeshcatPerception(meshcat))
    builder.Connect(segmenter.GetOutputPort("segmentation"), drawing.GetInputPort("segmentation"))
    builder.Connect(localizer.GetOutputPort("localization"), drawing.GetInputPort("localization"))
    builder.Connect(gate.GetOutputPort("plan"), drawing.GetInputPort("plan"))
    builder.Connect(gate.GetOutputPort("target"), drawing.GetInputPort("target"))
    if hardware:
        AddMeasuredArm(builder, meshcat, station.GetOutputPort("panda.position_measured"), scenario)
    return drawing


# The measured arm's drawing on hardware: wall-clock Hz (the hardware diagram runs at real time).
MEASURED_ARM_RATE_HZ = 30.0


def AddMeasuredArm(builder, meshcat, position_port, scenario):
    """Draws the Panda, the clip applier, the table and the trocar in ``meshcat`` at the joint positions on
    ``position_port`` (7, rad), MEASURED_ARM_RATE_HZ: a plant of its own that only places geometry (never
    simulated), a SceneGraph and a MeshcatVisualizer of its illustration. Returns the visualizer."""
    from pydrake.geometry import MeshcatVisualizer, MeshcatVisualizerParams, Role, SceneGraph
    from pydrake.multibody.parsing import Parser
    from pydrake.multibody.plant import MultibodyPlant
    from pydrake.systems.rendering import MultibodyPositionToGeometryPose

    from lapclip.models.robot import TABLE_URL, TROCAR_URL, AddPandaWithTool

    scene_graph = builder.AddNamedSystem("measured_arm.scene_graph", SceneGraph())
    plant = MultibodyPlant(0.0)
    plant.RegisterAsSourceForSceneGraph(scene_graph)
    parser = Parser(plant)
    AddPandaWithTool(plant, parser)
    (table,) = parser.AddModels(url=TABLE_URL)
    plant.WeldFrames(plant.world_frame(), plant.GetFrameByName("table", table))
    (trocar,) = parser.AddModels(url=TROCAR_URL)
    plant.WeldFrames(plant.world_frame(), plant.GetFrameByName("trocar", trocar), X_WR(scenario))
    plant.Finalize()
    to_pose = builder.AddNamedSystem("measured_arm.to_pose", MultibodyPositionToGeometryPose(plant))
    builder.Connect(position_port, to_pose.get_input_port())
    builder.Connect(to_pose.get_output_port(), scene_graph.get_source_pose_port(plant.get_source_id()))
    params = MeshcatVisualizerParams(role=Role.kIllustration, prefix="measured_arm",
                                     publish_period=1.0 / MEASURED_ARM_RATE_HZ)
    return MeshcatVisualizer.AddToBuilder(builder, scene_graph, meshcat, params)


def centrelines_W(phantom, scenario) -> dict:
    X = X_WP(scenario)
    return {name: X.multiply(np.asarray(v.centreline, float).T).T for name, v in phantom.vessels.items()}
