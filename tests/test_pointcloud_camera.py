"""Rendering helpers: back-projection, look-at poses, target labelling (the polyline maths: test_geometry.py)."""

import numpy as np
import pytest
from pydrake.math import RigidTransform

from lapclip.systems.geometry import look_at_pose, project_onto_polyline
from lapclip.systems.pointcloud.camera import (
    CloudRenderer,
    depth_to_points,
    intrinsics_matrix,
    label_targets,
    render_intrinsics,
)
from lapclip.systems.pointcloud.config import CameraConfig
from lapclip.systems.pointcloud.testscene import add_test_scene, make_test_scene
from lapclip.systems.types import ARTERY_OTHER, DUCT_OTHER, FAT, GALLBLADDER, TARGET_ARTERY, TARGET_DUCT


def test_depth_to_points_plane():
    K = intrinsics_matrix([40, 30, 50.0, 50.0, 19.5, 14.5])
    depth = np.full((30, 40), 0.5, np.float32)
    depth[0, 0] = np.nan
    depth[1, 1] = np.inf
    depth[2, 2] = 0.0
    pts, valid = depth_to_points(depth, K)
    assert pts.shape == (40 * 30 - 3, 3) and valid.sum() == len(pts)
    assert not valid[0, 0] and not valid[1, 1] and not valid[2, 2]
    assert np.allclose(pts[:, 2], 0.5)
    # pixel (u=39, v=29) has its centre at (39.5, 29.5) (Drake) -> x = (39.5 - 19.5) / 50 * 0.5
    assert np.isclose(pts[-1, 0], 20.0 / 50 * 0.5) and np.isclose(pts[-1, 1], 15.0 / 50 * 0.5)


def test_render_intrinsics_scaled():
    w, h, fx, fy, cx, cy = render_intrinsics(CameraConfig(render_scale=0.25))
    assert (w, h) == (480, 300) and fx == pytest.approx(687.5)
    assert cx == pytest.approx(959.5 / 4) and cy == pytest.approx(599.5 / 4)
    with pytest.raises(ValueError, match="render_scale"):
        render_intrinsics(CameraConfig(render_scale=0.0))


def test_look_at_pose_axes():
    X = look_at_pose([1.5, 0.25, 0.95], [0.6, 0.0, 0.04])
    R = X.rotation().matrix()
    z = np.array([0.6, 0.0, 0.04]) - [1.5, 0.25, 0.95]
    assert np.allclose(R[:, 2], z / np.linalg.norm(z))
    assert abs(R[2, 0]) < 1e-12          # image x is horizontal
    assert R[2, 1] < 0                   # image y points down in the world
    assert np.isclose(np.linalg.det(R), 1.0)


def _u_shape(r=0.01, leg=0.1):
    """Leg a up x = +r, a semicircle of radius r over the top, leg b down x = -r (z = 0)."""
    a = np.column_stack([np.full(50, r), np.linspace(-leg, 0, 50), np.zeros(50)])
    t = np.linspace(0, np.pi, 100)[1:-1]
    arc = np.column_stack([r * np.cos(t), r * np.sin(t), np.zeros_like(t)])
    b = np.column_stack([np.full(50, -r), np.linspace(0, -leg, 50), np.zeros(50)])
    return np.vstack([a, arc, b])


def test_label_targets_along_centreline_not_ball():
    line = _u_shape()
    centre = np.array([0.01, -0.01, 0.0])  # on leg a, 10 mm below the bend
    pts = np.array([centre + [0.001, 0, 0],          # at the centre, on the vessel wall
                    centre + [0.001, -0.025, 0],     # 25 mm along leg a: target
                    centre + [0.001, -0.035, 0],     # 35 mm along: not target
                    [-0.011, -0.01, 0.0],            # leg b: 20 mm away in 3D, 51 mm along: not target
                    [0.0, 0.011, 0.0],               # top of the bend: 10 + 15.7 mm along: target
                    centre + [0.01, 0, 0]])          # 10 mm off the centreline: not target
    assert np.linalg.norm(pts[3] - centre) < 0.03   # a 30 mm ball would take it
    labels = np.full(len(pts), DUCT_OTHER)
    out = label_targets(pts, labels, {"cystic_duct": line}, {"cystic_duct": centre}, 0.03,
                        {"cystic_duct": 0.002}, 0.001)
    assert list(out) == [TARGET_DUCT, TARGET_DUCT, DUCT_OTHER, DUCT_OTHER, TARGET_DUCT, DUCT_OTHER]
    # other classes are never relabelled; without radii only the arc length counts
    out2 = label_targets(pts, np.full(len(pts), FAT), {"cystic_duct": line}, {"cystic_duct": centre})
    assert np.all(out2 == FAT)
    out3 = label_targets(pts, labels, {"cystic_duct": line}, {"cystic_duct": centre}, 0.03)
    assert out3[5] == TARGET_DUCT


@pytest.fixture(scope="module")
def rendered():
    cam = CameraConfig(render_scale=0.2, depth_min=0.1, depth_max=1.0)
    renderer = CloudRenderer(cam)
    scene = make_test_scene(3)
    X_WP = RigidTransform([0.55, 0.0, 0.0])
    renderer.set_scene(lambda sg: add_test_scene(sg, scene, X_WP))
    X_WC = look_at_pose([0.75, 0.1, 0.3], [0.6, 0.0, 0.04])
    depth, classes = renderer.render(X_WC)
    return renderer, scene, X_WP, X_WC, depth, classes


def test_renderer_depth_and_classes(rendered):
    renderer, scene, X_WP, X_WC, depth, classes = rendered
    w, h = int(renderer.intrinsics[0]), int(renderer.intrinsics[1])
    assert depth.shape == (h, w) and classes.shape == (h, w) and depth.dtype == np.float32
    present = set(np.unique(classes[np.isfinite(depth)]))
    assert {0, GALLBLADDER, FAT, DUCT_OTHER, ARTERY_OTHER} <= present
    # the depth of the look-at point (image centre) is about its distance along the optical axis
    d_centre = depth[h // 2, w // 2]
    expected = np.linalg.norm(np.array([0.75, 0.1, 0.3]) - [0.6, 0.0, 0.04])
    assert abs(d_centre - expected) < 0.03


def test_rendered_targets_lie_on_the_vessel(rendered):
    renderer, scene, X_WP, X_WC, depth, classes = rendered
    pts, valid = depth_to_points(depth, renderer.K)
    X_CP = X_WC.inverse() @ X_WP
    R, p = X_CP.rotation().matrix(), X_CP.translation()
    lines = {v: scene.vessels[v].centreline @ R.T + p for v in scene.vessels}
    centres = {v: R @ scene.target_centres[v] + p for v in scene.vessels}
    radii = {v: scene.vessels[v].radius for v in scene.vessels}
    labels = label_targets(pts, classes[valid], lines, centres, 0.03, radii, 0.0015)
    for v, lab in (("cystic_duct", TARGET_DUCT), ("cystic_artery", TARGET_ARTERY)):
        sel = labels == lab
        assert sel.sum() > 20
        s, d = project_onto_polyline(pts[sel], lines[v])
        s_c, _ = project_onto_polyline(centres[v][None], lines[v])
        assert np.all(np.abs(s - s_c) <= 0.03 + 1e-9)
        assert np.all(d <= radii[v] + 0.0015 + 1e-9)
        assert np.ptp(s) > 0.04  # the visible region spans most of the 60 mm


def test_back_projection_matches_the_renderer():
    """A rendered tilted plane z = 0.5 + 0.5 x back-projects onto itself (pixel-centre convention)."""
    from pydrake.geometry import Box, GeometryInstance, PerceptionProperties, RenderLabel
    from pydrake.math import RotationMatrix
    cam = CameraConfig(width=64, height=48, fx=50.0, fy=50.0, cx=31.5, cy=23.5, depth_min=0.1,
                       depth_max=3.0)
    renderer = CloudRenderer(cam)

    def add(sg):
        src = sg.RegisterSource("plane")
        R = RotationMatrix.MakeYRotation(-np.arctan(0.5))
        gi = GeometryInstance(RigidTransform(R, [0, 0, 0.5]), Box(2, 2, 1e-4), "plane")
        props = PerceptionProperties()
        props.AddProperty("label", "id", RenderLabel(1000))
        gi.set_perception_properties(props)
        sg.RegisterAnchoredGeometry(src, gi)

    renderer.set_scene(add)
    depth, _ = renderer.render(RigidTransform())
    pts, _ = depth_to_points(depth, renderer.K)
    residual = pts[:, 2] - (0.5 + 0.5 * pts[:, 0])
    assert np.abs(residual - np.median(residual)).max() < 1e-5


def test_render_before_scene_is_an_error():
    with pytest.raises(RuntimeError, match="set_scene"):
        CloudRenderer(CameraConfig(render_scale=0.1)).render(RigidTransform())


def test_calibration_error_moves_the_believed_pose_not_the_rendered_one():
    from lapclip.diagrams.scenario import LoadScenario
    from lapclip.diagrams.station import MakeStation
    from lapclip.systems.pointcloud.camera import believed_camera_pose, camera_pose

    s = LoadScenario(scenario_name="Sim", data="{camera: {calibration_error: {position_m: [0.0005, 0, 0], "
                                                "rpy_deg: [0, 0, 0.1]}}}")
    X_true, X_bel = camera_pose(s.camera), believed_camera_pose(s.camera)
    assert np.allclose(X_bel.translation() - X_true.translation(), [0.0005, 0, 0])
    angle = X_true.rotation().inverse().multiply(X_bel.rotation()).ToAngleAxis().angle()
    assert np.degrees(angle) == pytest.approx(0.1, abs=1e-9)
    station = MakeStation(s)
    ctx = station.CreateDefaultContext()
    X_port = station.GetOutputPort("camera.X_WC").Eval(ctx)
    assert np.allclose(X_port.GetAsMatrix4(), X_bel.GetAsMatrix4())
    sensor = station.GetSubsystemByName("camera")
    assert np.allclose(sensor.default_X_PB().GetAsMatrix4(), X_true.GetAsMatrix4())   # renders from the truth


def test_calibration_error_is_refused_on_the_real_bench_and_checked_for_shape():
    from lapclip.diagrams.scenario import LoadScenario, ScenarioError
    from lapclip.diagrams.station import MakeStation

    with pytest.raises(ScenarioError, match="calibration_error.position_m"):
        LoadScenario(scenario_name="Sim", data="{camera: {calibration_error: {position_m: [0.001]}}}")
    s = LoadScenario(scenario_name="Hardware", data="{hardware: {lcm_bus: default}, camera: {calibration_error: "
                                                    "{position_m: [0.001, 0, 0]}}}")
    with pytest.raises(ValueError, match="simulation setting"):
        MakeStation(s, hardware=True)
