"""SplineLocalizer: ports, forced and periodic updates, outputs, bad input."""

import numpy as np
import pytest
from pydrake.systems.analysis import Simulator

from lapclip.systems.geometry import look_at_pose
from lapclip.systems.localizer import synthetic as syn
from lapclip.systems.localizer.config import LocalizerConfig
from lapclip.systems.localizer.system import SplineLocalizer
from lapclip.systems.types import Localization, Segmentation

X_WC = look_at_pose(syn.BENCH_CAMERA_W, syn.BENCH_LOOK_AT_W)


def segmentation(capture_id=0, artery=True):
    parts, labels = [], []
    for lab, y in ((1, -0.02), (2, 0.02)):
        if lab == 2 and not artery:
            continue
        pts, _ = syn.tube_surface(syn.straight([0.57, y, 0.04], [0.63, y, 0.05]), (0, 1), radius=0.0025,
                                  p_W_camera=syn.BENCH_CAMERA_W, seed=lab)
        parts.append(X_WC.inverse().multiply(pts.T).T)
        labels.append(np.full(len(pts), lab, np.uint8))
    pts = np.vstack(parts).astype(np.float32)
    return Segmentation(points=pts, labels=np.concatenate(labels), scores=np.zeros((len(pts), 3), np.float32),
                        X_WC=X_WC, capture_id=capture_id, reason="")


@pytest.fixture
def system():
    s = SplineLocalizer(LocalizerConfig())
    return s, s.CreateDefaultContext()


def test_ports(system):
    s, _ = system
    assert s.num_input_ports() == 1 and s.GetInputPort("segmentation")
    assert s.GetOutputPort("localization") and s.GetOutputPort("status")


def test_forced_update_localizes_both_vessels(system):
    s, ctx = system
    assert "waiting" in s.GetOutputPort("status").Eval(ctx)
    s.GetInputPort("segmentation").FixValue(ctx, segmentation(7))
    s.ExecuteForcedEvents(ctx)
    loc = s.GetOutputPort("localization").Eval(ctx)
    assert isinstance(loc, Localization) and loc.capture_id == 7
    assert [t.vessel for t in loc.targets] == ["cystic_duct"] * 3 + ["cystic_artery"] * 3
    assert all(t.found for t in loc.targets)
    for v, y in (("cystic_duct", -0.02), ("cystic_artery", 0.02)):
        assert loc.status[v].found and loc.status[v].n_points >= 15 and loc.status[v].residual_m < 0.001
        assert loc.splines_W[v].frame == "W" and loc.splines_C[v].frame == "C"
        mid = [t for t in loc.targets if t.vessel == v][1]
        # on the true centreline (lateral error), near its middle (the region's voxelised ends shift it)
        axis = np.array([0.06, 0.0, 0.01]) / np.linalg.norm([0.06, 0.0, 0.01])
        rel = mid.p_W - np.array([0.60, y, 0.045])
        assert np.linalg.norm(rel - (rel @ axis) * axis) < 3e-4 and abs(rel @ axis) < 1.5e-3
        # the W spline is the C spline moved by X_WC
        np.testing.assert_allclose(loc.splines_W[v].point(0.01), X_WC.multiply(loc.splines_C[v].point(0.01)),
                                   atol=1e-12)
    assert "capture 7" in s.GetOutputPort("status").Eval(ctx)


def test_same_capture_is_not_recomputed_and_new_one_is(system, monkeypatch):
    import lapclip.systems.localizer.system as module

    calls = []
    real = module.localize_segmentation
    monkeypatch.setattr(module, "localize_segmentation",
                        lambda seg, cfg: calls.append(seg.capture_id) or real(seg, cfg))
    s, ctx = system
    s.GetInputPort("segmentation").FixValue(ctx, segmentation(1))
    s.ExecuteForcedEvents(ctx)
    s.ExecuteForcedEvents(ctx)
    assert calls == [1]
    s.GetInputPort("segmentation").FixValue(ctx, segmentation(2, artery=False))
    s.ExecuteForcedEvents(ctx)
    loc = s.GetOutputPort("localization").Eval(ctx)
    assert loc.capture_id == 2 and not loc.status["cystic_artery"].found
    assert "0 points < 15" in s.GetOutputPort("status").Eval(ctx)
    assert all(np.isnan(t.p_W).all() for t in loc.targets[3:]) and len(loc.targets) == 6
    assert calls == [1, 2]


def test_periodic_update_in_a_simulator(system):
    s, ctx = system
    s.GetInputPort("segmentation").FixValue(ctx, segmentation(3))
    Simulator(s, ctx).AdvanceTo(0.05)
    assert s.GetOutputPort("localization").Eval(ctx).capture_id == 3


@pytest.mark.parametrize("seg, why", [
    (Segmentation(capture_id=4, reason="camera returned no points"), "not localized"),
    (Segmentation(points=np.full((50, 3), np.nan, np.float32), labels=np.ones(50, np.uint8), capture_id=4,
                  reason=""), "0 points < 15"),
    (Segmentation(points=np.zeros((50, 3), np.float32), labels=np.ones(20, np.uint8), capture_id=4, reason=""),
     "do not match"),
])
def test_bad_input_never_raises(system, seg, why):
    s, ctx = system
    s.GetInputPort("segmentation").FixValue(ctx, seg)
    s.ExecuteForcedEvents(ctx)
    loc = s.GetOutputPort("localization").Eval(ctx)
    assert why in s.GetOutputPort("status").Eval(ctx)
    assert len(loc.targets) == 6 and not any(t.found for t in loc.targets)


def test_bad_config_is_one_clear_error():
    with pytest.raises(ValueError, match="surface_correction"):
        SplineLocalizer(LocalizerConfig(surface_correction="up"))


def test_config_loads_from_yaml_with_every_field():
    from pydrake.common.yaml import yaml_load_typed

    text = """
    min_points: 20
    smoothing_per_point_m2: 2.0e-7
    fractions: [0.3, 0.5, 0.7]
    surface_correction: view
    tube_degree: 2
    tube_huber_m: 0.001
    vessel_radius_m: 0.002
    course_W: [0.0, 1.0, 0.0]
    p_WR: [0.5, 0.1, 0.3]
    min_clip_angle_rad: 0.5
    update_period_s: 0.1
    skeleton: {knn: 7, laplacian_weight_init: 2.0, laplacian_weight_growth: 3.0, laplacian_weight_max: 100.0,
               attraction_weight_max: 50.0, max_iterations: 4, thickness_ratio_stop: 0.1, node_spacing_m: 0.004,
               node_source: points, component_gap_m: 0.02, min_length_m: 0.02, min_aspect: 2.0}
    """
    c = yaml_load_typed(schema=LocalizerConfig, data=text)
    assert c.min_points == 20 and c.fractions == [0.3, 0.5, 0.7] and c.skeleton.knn == 7
    assert c.skeleton.node_source == "points" and c.course_W == [0.0, 1.0, 0.0]
    SplineLocalizer(c)  # valid
    assert yaml_load_typed(schema=LocalizerConfig, data="{}") == LocalizerConfig()
