"""Meshcat drawing of perception results (headless) and the class palette."""

from __future__ import annotations

import numpy as np
import pytest
from pydrake.geometry import Meshcat
from pydrake.math import RigidTransform

from lapclip.systems.logger.fixtures import fake_localize, fake_segment, make_cloud, make_plan
from lapclip.systems.types import NUM_CLASSES, ClipTarget
from lapclip.systems.viz.common import CLASS_COLORS_HEX, CLASS_COLORS_RGB, UNKNOWN_COLOR_RGB, class_colors, sample_curve
from lapclip.systems.viz.meshcat_draw import (
    draw_clip,
    draw_cloud,
    draw_localization,
    draw_plan,
    draw_segmentation,
    draw_splines,
    draw_targets,
    show_during,
    static_html_commands,
)


@pytest.fixture(scope="module")
def meshcat():
    return Meshcat()


def _drawn(meshcat, path: str) -> list[bytes]:
    """Commands in the static HTML export that set an object or transform at exactly ``path``."""
    key = path.encode()
    return [c for c in static_html_commands(meshcat.StaticHtml()) if key in c]


def test_draw_cloud_colours_by_class(meshcat):
    cloud = make_cloud(0, n=200)
    points_W = (cloud.X_WC @ cloud.points.astype(float).T).T
    draw_cloud(meshcat, "/test/cloud", points_W, cloud.labels)
    commands = _drawn(meshcat, "/test/cloud")
    assert len(commands) == 1 and b"set_object" in commands[0]
    # The colours travel as float32 RGB (the uint8 channel / 255): the duct colour is in the message.
    duct = (np.round(255 * CLASS_COLORS_RGB[1]) / 255).astype("<f4").tobytes()
    assert duct in commands[0]
    with pytest.raises(ValueError, match="200 points but 3 labels"):
        draw_cloud(meshcat, "/test/bad", points_W, np.zeros(3))
    with pytest.raises(ValueError, match=r"\(N, 3\)"):
        draw_cloud(meshcat, "/test/bad", np.zeros((5, 2)))


def test_draw_splines_targets_plan_clip(meshcat):
    cloud = make_cloud(1)
    loc = fake_localize(fake_segment(cloud.points, 1))
    loc.splines_W["cystic_artery"] = None  # a vessel without a spline is not drawn, nor its targets
    loc.targets = [t if t.vessel == "cystic_duct" else t.replace(found=False) for t in loc.targets]
    draw_splines(meshcat, "/test/splines", loc.splines_W)
    draw_targets(meshcat, "/test/targets", loc.targets)
    draw_plan(meshcat, "/test/plan", make_plan("p1"))
    draw_plan(meshcat, "/test/plan2", make_plan("p2", ok=False))
    draw_clip(meshcat, "/test/clips/0", RigidTransform([0.6, 0.0, 0.04]))
    assert _drawn(meshcat, "/test/splines/cystic_duct")
    assert not _drawn(meshcat, "/test/splines/cystic_artery")
    for i in range(3):
        assert _drawn(meshcat, f"/test/targets/cystic_duct/{i}/X_WT/z-axis")
        assert _drawn(meshcat, f"/test/targets/cystic_duct/{i}/point")
    assert _drawn(meshcat, "/test/plan2/tip_path")
    assert _drawn(meshcat, "/test/plan/tip_path") and _drawn(meshcat, "/test/plan/X_WT_target/x-axis")
    assert _drawn(meshcat, "/test/clips/0")
    assert meshcat.HasPath("/test/targets/cystic_duct/2/X_WT")
    assert not meshcat.HasPath("/test/targets/cystic_artery/0")


def test_palette_is_fixed_distinct_and_marks_unknown_labels():
    assert CLASS_COLORS_RGB.shape == (NUM_CLASSES, 3) and len(set(CLASS_COLORS_HEX)) == NUM_CLASSES
    assert CLASS_COLORS_HEX[1] == "#00bfff" and CLASS_COLORS_HEX[2] == "#f226d9"
    # The targets stand apart from each other, from the background and from the phantom's red-brown liver and
    # artery meshes (models/phantom/scene.py): at least 0.5 apart in RGB.
    from lapclip.models.phantom.scene import MESH_KEY_COLOUR

    scene = [np.array(MESH_KEY_COLOUR[k][:3]) for k in ("liver", "cystic_artery", "gallbladder", "cystic_duct")]
    for target in CLASS_COLORS_RGB[[1, 2]]:
        for other in [CLASS_COLORS_RGB[0], *scene]:
            assert np.linalg.norm(target - other) > 0.5, (target, other)
    assert np.linalg.norm(CLASS_COLORS_RGB[1] - CLASS_COLORS_RGB[2]) > 0.5
    colors = class_colors(np.array([0, 2, 6, 255, -1]))
    np.testing.assert_array_equal(colors[:3], CLASS_COLORS_RGB[[0, 2, 6]])
    np.testing.assert_array_equal(colors[3], UNKNOWN_COLOR_RGB)
    np.testing.assert_array_equal(colors[4], UNKNOWN_COLOR_RGB)


class _ByArcLength:
    """A straight 0.1 m curve offering only evaluate(s) and a length."""

    length = 0.1

    def evaluate(self, s):
        return np.array([float(s), 0.0, 0.0])


def test_sample_curve_accepts_arrays_and_spline_like_objects():
    assert sample_curve(None) is None
    arr = np.arange(12.0).reshape(4, 3)
    np.testing.assert_array_equal(sample_curve(arr), arr)

    class Sampler:
        def sample(self, n):
            return np.zeros((n, 3)) + np.arange(n)[:, None]

    assert sample_curve(Sampler(), 5).shape == (5, 3)
    pts = sample_curve(_ByArcLength(), 11)
    np.testing.assert_allclose(pts[:, 0], np.linspace(0, 0.1, 11))
    with pytest.raises(TypeError, match="cannot sample"):
        sample_curve(object())


def test_segmentation_localization_and_timed_visibility_in_a_recording():
    meshcat = Meshcat()
    cloud = make_cloud(2)
    seg = fake_segment(cloud.points, 2)
    meshcat.StartRecording(frames_per_second=10.0)
    draw_segmentation(meshcat, "/rec/segmentation/2", seg)
    draw_localization(meshcat, "/rec/localization/2", fake_localize(seg))
    show_during(meshcat, "/rec/segmentation/2", 1.0, 2.0)
    meshcat.StopRecording()
    meshcat.PublishRecording()
    commands = static_html_commands(meshcat.StaticHtml())
    assert any(b"/rec/segmentation/2" in c and b"set_object" in c for c in commands)
    assert any(b"/rec/localization/2/splines/cystic_duct" in c for c in commands)
    assert any(b"/rec/localization/2/targets/cystic_artery/0/X_WT" in c for c in commands)
    animation = [c for c in commands if b"set_animation" in c]
    assert len(animation) == 1 and b"/rec/segmentation/2" in animation[0] and b"visible" in animation[0]


def test_meshcat_perception_system_draws_each_capture_and_hides_the_previous(meshcat):
    from pydrake.systems.analysis import Simulator

    from lapclip.systems.viz.system import MeshcatPerception

    system = MeshcatPerception(meshcat, prefix="/test/perception")
    sim = Simulator(system)
    ctx = sim.get_mutable_context()
    system.GetInputPort("plan").FixValue(ctx, None)
    for k in (0, 1):
        cloud = make_cloud(k)
        seg = fake_segment(cloud.points, k)
        loc = fake_localize(seg)
        system.GetInputPort("segmentation").FixValue(ctx, seg)
        system.GetInputPort("localization").FixValue(ctx, loc)
        sim.AdvanceTo(0.06 * (k + 1))
        assert _drawn(meshcat, f"/test/perception/capture_{k}/cloud")
    assert _drawn(meshcat, "/test/perception/capture_0/cloud")     # kept for the replay, hidden live


def test_curves_are_tubes_and_the_current_target_is_marked(meshcat):
    from lapclip.systems.viz.meshcat_draw import draw_current_target, draw_tube, tube_mesh

    line = np.c_[np.linspace(0.0, 0.1, 11), np.zeros(11), np.zeros(11)]
    vertices, faces = tube_mesh(line, 0.002, sides=8)
    assert vertices.shape == (3, 11 * 8 + 2) and faces.shape == (3, 10 * 8 * 2 + 2 * 8)
    radial = np.hypot(vertices[1, :-2], vertices[2, :-2])
    np.testing.assert_allclose(radial, 0.002, rtol=1e-9)                    # every ring at the radius
    assert tube_mesh(line[:1], 0.002)[1].shape == (3, 0)                     # one point: nothing to draw
    draw_tube(meshcat, "/test/tube", line)
    assert meshcat.HasPath("/test/tube")
    draw_tube(meshcat, "/test/tube", line[:1])
    assert not meshcat.HasPath("/test/tube")
    target = ClipTarget(vessel="cystic_duct", index=1, fraction=0.5, p_W=np.array([0.6, 0.0, 0.04]),
                        X_WT=RigidTransform([0.6, 0.0, 0.04]), found=True)
    draw_current_target(meshcat, "/test/current", target)
    for part in ("halo", "ring", "pin"):
        assert meshcat.HasPath(f"/test/current/{part}")
    draw_current_target(meshcat, "/test/current", target.replace(found=False))
    assert not meshcat.HasPath("/test/current")


def test_meshcat_perception_shows_only_the_running_plan_and_the_current_target():
    from pydrake.systems.analysis import Simulator

    from lapclip.systems.viz.system import MeshcatPerception

    m = Meshcat()
    system = MeshcatPerception(m, prefix="/test/perception")
    sim = Simulator(system)
    ctx = sim.get_mutable_context()
    cloud = make_cloud(0)
    seg = fake_segment(cloud.points, 0)
    system.GetInputPort("segmentation").FixValue(ctx, seg)
    system.GetInputPort("localization").FixValue(ctx, fake_localize(seg))
    system.GetInputPort("plan").FixValue(ctx, make_plan("p1"))
    target = fake_localize(seg).targets[0]
    system.GetInputPort("target").FixValue(ctx, target)
    sim.AdvanceTo(0.06)
    assert m.HasPath("/drake/plans/p1/tip_path") and m.HasPath("/drake/current_target/pin")

    def visible(path):  # the packed set_property message ends with msgpack's True (c3) or False (c2)
        return m._GetPackedProperty(path, "visible").endswith(b"\xc3")

    assert visible("/drake/plans/p1")
    system.GetInputPort("plan").FixValue(ctx, None)       # done or withdrawn: its drawing is hidden
    system.GetInputPort("target").FixValue(ctx, None)
    sim.AdvanceTo(0.12)
    assert not visible("/drake/plans/p1") and not m.HasPath("/drake/current_target")
    system.GetInputPort("plan").FixValue(ctx, make_plan("p2"))
    sim.AdvanceTo(0.18)
    assert visible("/drake/plans/p2") and not visible("/drake/plans/p1")
