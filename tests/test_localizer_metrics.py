"""Chamfer (to the curve and the reference's nearest-sample variant), success, localize_and_score."""

import numpy as np
import pytest

from lapclip.systems.geometry import look_at_pose
from lapclip.systems.localizer import synthetic as syn
from lapclip.systems.localizer.metrics import (
    centreline_region,
    chamfer_centreline,
    chamfer_nearest_sample,
    chamfer_to_curve,
    localize_and_score,
    spline_found_rate,
    success,
)
from lapclip.systems.localizer.spline import fit_vessel_spline


def line(p0, p1, n=10):
    return fit_vessel_spline(np.linspace(p0, p1, n), 0.0)


def test_chamfer_parallel_lines_is_the_offset():
    ref = line([0, 0, 0], [0.06, 0, 0])
    pred = line([-0.01, 0.001, 0], [0.07, 0.001, 0])
    assert chamfer_to_curve(ref, pred) == pytest.approx(0.001, abs=1e-9)


def test_chamfer_hand_computed_short_prediction():
    # reference 100 mm along x; prediction covers only x in [0, 50 mm]: the trimmed reference samples
    # 20..179 of 200 evenly spaced points are at s_i = i * 0.1 / 199 and those beyond 50 mm are
    # (s_i - 0.05) from the prediction's end point
    ref = line([0, 0, 0], [0.1, 0, 0])
    pred = line([0, 0, 0], [0.05, 0, 0])
    s = np.arange(20, 180) * 0.1 / 199
    expected = np.mean(np.maximum(s - 0.05, 0.0))
    assert chamfer_to_curve(ref, pred) == pytest.approx(expected, abs=1e-9)
    assert chamfer_to_curve(ref, None) != chamfer_to_curve(ref, None)  # NaN when missing


def test_nearest_sample_variant_is_biased_upward():
    ref = line([0.0, 0, 0], [0.06, 0, 0])
    pred = line([-0.05, 0, 0], [0.11, 0, 0])  # same line, longer: 200 samples are 0.8 mm apart
    exact = chamfer_to_curve(ref, pred)
    biased = chamfer_nearest_sample(ref, pred)
    spacing = 0.16 / 199
    assert exact < 1e-9 and 0.1 * spacing < biased <= 0.5 * spacing + 1e-12


def test_success_and_found_rate():
    assert success(0.0007) and not success(0.00075) and not success(float("nan"))
    assert spline_found_rate([{"found": True}, {"found": False}, {"found": True}, {"found": True}]) == 0.75


def test_centreline_region_is_60mm_around_the_centre():
    cl = np.linspace([0.0, 0, 0], [0.2, 0, 0], 50)
    reg = centreline_region(cl, np.array([0.08, 0.002, 0.0]))
    assert reg.shape == (200, 3)
    np.testing.assert_allclose([reg[0, 0], reg[-1, 0]], [0.05, 0.11], atol=1e-4)
    pred = line([0.0, 0.0005, 0], [0.2, 0.0005, 0])
    assert chamfer_centreline(cl, None, pred) == pytest.approx(0.0005, abs=1e-9)


def make_sample(seed=0, with_artery=True):
    """A sample dict as the generator writes it: duct (label 1), artery (2), background, in C."""
    X_WC = look_at_pose(syn.BENCH_CAMERA_W, syn.BENCH_LOOK_AT_W)
    X_CW = X_WC.inverse()
    parts, labels, sample = [], [], {"X_WC": X_WC.GetAsMatrix4(), "kind": "phantom", "seed": seed}
    vessels = {"cystic_duct": (1, -0.02), "cystic_artery": (2, 0.02)}
    for v, (lab, y) in vessels.items():
        full = syn.straight([0.50, y, 0.035], [0.70, y, 0.055])  # 200 mm vessel; the region is its middle 60 mm
        pts, _ = syn.tube_surface(full, (0.35, 0.65), radius=0.0025, p_W_camera=syn.BENCH_CAMERA_W, seed=seed + lab)
        cl = full(np.linspace(0, 1, 100))
        sample[f"centreline_{v}"] = X_CW.multiply(cl.T).T
        sample[f"target_centre_{v}"] = X_CW.multiply(full(np.array([0.5]))[0])
        sample[f"radius_{v}"] = 0.0025
        if lab == 2 and not with_artery:
            continue
        parts.append(X_CW.multiply(pts.T).T)
        labels.append(np.full(len(pts), lab, np.uint8))
    bg = np.random.default_rng(seed).uniform([-0.2, -0.2, 1.2], [0.2, 0.2, 1.4], (300, 3))
    sample["points"] = np.vstack(parts + [bg]).astype(np.float32)
    sample["labels"] = np.concatenate(labels + [np.zeros(300, np.uint8)])
    return sample


def test_localize_and_score_ground_truth():
    s = make_sample()
    rows = localize_and_score(s["points"], s["labels"], s)
    assert [r["vessel"] for r in rows] == ["cystic_duct", "cystic_artery"]
    for r in rows:
        assert r["found"] and r["reference_found"] and r["n_points"] >= 15
        assert r["chamfer_mm"] < 1e-6 and r["success"]  # prediction == reference
        assert r["chamfer_centreline_mm"] < 0.3 and r["success_centreline"]


def test_localize_and_score_missing_and_wrong_predictions():
    s = make_sample(with_artery=True)
    pred = s["labels"].copy()
    pred[pred == 2] = 0  # the network missed the artery
    duct = np.flatnonzero(pred == 1)
    pred[duct[: len(duct) // 2]] = 0  # and half the duct
    rows = localize_and_score(s["points"], pred, s)
    duct_row, artery_row = rows
    assert duct_row["found"] and duct_row["chamfer_mm"] > 0.0
    assert duct_row["chamfer_nearest_sample_mm"] >= duct_row["chamfer_mm"]
    assert not artery_row["found"] and not artery_row["success"] and np.isnan(artery_row["chamfer_mm"])
    assert "no spline" in artery_row["reason"]


def test_centreline_region_limited_to_the_visible_part():
    cl = np.linspace([0.0, 0, 0], [0.2, 0, 0], 50)
    visible = np.linspace([0.07, 0.0025, 0], [0.15, 0.0025, 0], 20)  # the region's start is occluded
    reg = centreline_region(cl, np.array([0.08, 0.0, 0.0]), visible_points=visible)
    np.testing.assert_allclose([reg[0, 0], reg[-1, 0]], [0.07, 0.11], atol=1e-4)
    pred = line([0.07, 0.0, 0], [0.12, 0.0, 0])
    assert chamfer_centreline(cl, np.array([0.08, 0, 0]), pred, visible_points=visible) < 1e-6
    assert chamfer_centreline(cl, np.array([0.08, 0, 0]), pred) > 1e-3
