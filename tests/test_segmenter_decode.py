"""Tests of the target-region decoder (one contiguous region of defined length per vessel)."""

import numpy as np
import pytest

from lapclip.systems.segmenter.decode import (
    best_window,
    completed_labels,
    debiased_labels,
    decode_target_regions,
    merged_labels,
)


def _tube(n_along=120, length=0.12, r=0.0025, y=0.0, seed=0):
    """Surface points of a straight tube along x (upper half, as the camera sees it), 1 mm spacing."""
    rng = np.random.default_rng(seed)
    s = np.repeat(np.linspace(0.0, length, n_along), 5)
    a = np.tile(np.linspace(0.2, np.pi - 0.2, 5), n_along)
    pts = np.c_[s, y + r * np.cos(a), r * np.sin(a)] + rng.normal(0, 1e-4, (len(s), 3))
    return pts, s


def _probs(n, cls, p=0.9):
    out = np.full((n, 7), (1 - p) / 6)
    out[np.arange(n), cls] = p
    return out


def test_best_window_hand_case():
    s = np.array([0.0, 1.0, 2.0, 3.0, 4.0, 5.0])
    score = np.array([-1.0, 2.0, -0.5, 2.0, -3.0, 1.0])
    assert sorted(best_window(s, score, 2.0)) == [1, 2, 3]  # 3.5 beats [3, 4, 5] (0) and [0, 1, 2] (0.5)
    # Shorter than the window: the best prefix or suffix ([0..3] = 2.5, not [1..5] = 1.5, nor all = 0.5).
    assert sorted(best_window(s, score, 10.0)) == [0, 1, 2, 3]


def test_region_has_the_defined_length_where_the_evidence_is():
    pts, s = _tube()
    # Network: target (class 1) confidently on 45-75 mm only, non-target duct (5) elsewhere, weakly
    # target-leaning on 30-45 and 75-90 mm: argmax gives a 30 mm region, the decoder 60 mm.
    cls = np.where((s > 0.045) & (s < 0.075), 1, 5)
    probs = _probs(len(s), cls)
    weak = ((s > 0.030) & (s <= 0.045)) | ((s >= 0.075) & (s < 0.090))
    probs[weak, 1], probs[weak, 5] = 0.48, 0.45
    lab, notes = decode_target_regions(pts, probs)
    sel = s[lab == 1]
    assert sel.max() - sel.min() == pytest.approx(0.060, abs=0.002)
    assert sel.min() == pytest.approx(0.030, abs=0.002)
    assert not (lab == 2).any() and any("label 2" in n for n in notes)
    arg = merged_labels(probs)
    assert s[arg == 1].max() - s[arg == 1].min() < 0.062 and (arg == 1).sum() < (lab == 1).sum()


def test_middle_places_the_window_on_the_vessels_middle_not_where_the_evidence_is():
    pts, s = _tube(n_along=160, length=0.16)
    # Target evidence on 10-70 mm of a 160 mm vessel (a network that learnt another phantom's habit);
    # the definition puts the region at 50-110 mm, 30 mm either side of the vessel's middle.
    probs = _probs(len(s), np.where((s > 0.010) & (s < 0.070), 1, 5))
    region, _ = decode_target_regions(pts, probs)
    middle, _ = decode_target_regions(pts, probs, place="middle")
    assert s[region == 1].min() == pytest.approx(0.010, abs=0.003)
    sel = s[middle == 1]
    assert sel.min() == pytest.approx(0.050, abs=0.004) and sel.max() == pytest.approx(0.110, abs=0.004)


def test_stray_target_points_off_the_vessel_are_dropped_and_vessels_kept_apart():
    duct, s = _tube()
    artery, sa = _tube(y=0.03, seed=1)
    blob = np.random.default_rng(2).normal([0.06, -0.05, 0.0], 0.002, (20, 3))  # on fat, 50 mm away
    pts = np.vstack([duct, artery, blob])
    cls = np.r_[np.where(np.abs(s - 0.06) < 0.03, 1, 5), np.where(np.abs(sa - 0.05) < 0.03, 2, 6),
                np.full(len(blob), 1)]
    lab, notes = decode_target_regions(pts, _probs(len(pts), cls))
    assert not notes
    assert not lab[len(duct) + len(artery):].any()  # the stray blob lost its target label
    d, a = lab[:len(duct)], lab[len(duct):len(duct) + len(artery)]
    assert set(np.unique(d)) == {0, 1} and set(np.unique(a)) == {0, 2}
    assert s[d == 1].mean() == pytest.approx(0.06, abs=0.002) and sa[a == 2].mean() == pytest.approx(0.05, abs=0.002)


def test_tissue_touching_the_vessel_is_left_out_of_the_window():
    pts, s = _tube()
    probs = _probs(len(s), np.where(np.abs(s - 0.06) < 0.03, 1, 5))
    fatty = np.flatnonzero(np.abs(s - 0.06) < 0.005)[::2]  # vessel by a hair, but the network suspects fat
    probs[fatty] = 0.0
    probs[fatty, 4], probs[fatty, 1], probs[fatty, 5] = 0.45, 0.35, 0.20
    lab, _ = decode_target_regions(pts, probs)
    assert not lab[fatty].any()
    assert (lab[np.abs(s - 0.06) < 0.028] == 1).sum() == (np.abs(s - 0.06) < 0.028).sum() - len(fatty)
    lab_all, _ = decode_target_regions(pts, probs, tissue_odds=0.0)
    assert (lab_all[fatty] == 1).all()


def test_bad_shapes_and_tiny_vessels():
    pts, s = _tube(n_along=2)
    with pytest.raises(ValueError, match="probs7"):
        decode_target_regions(pts, np.zeros((len(pts), 3)))
    lab, notes = decode_target_regions(pts, _probs(len(pts), np.ones(len(pts), int)))
    assert (lab == 1).all() and "argmax labels kept" in notes[0]  # 10 points: the network's labels stay


def test_debiased_labels_divide_the_class_weights_out():
    """Weights 0.01 / 0.5 / 0.5 (inverse frequencies: background 50x as common): at power 0.5 a point needs
    p_target / p_background > sqrt(0.5 / 0.01) = 7.07 to stay target, where the argmax needs > 1."""
    p7 = np.zeros((4, 7))
    p7[:, 0] = [0.2, 0.1, 0.05, 0.6]
    p7[:, 1] = [0.8, 0.9, 0.0, 0.4]
    p7[:, 2] = [0.0, 0.0, 0.95, 0.0]
    w3 = [0.01, 0.5, 0.5]
    assert merged_labels(p7).tolist() == [1, 1, 2, 0]
    assert debiased_labels(p7, w3, 0.5).tolist() == [0, 1, 2, 0]          # 4 < 7.07 < 9 < 19
    assert debiased_labels(p7, w3, 0.0).tolist() == merged_labels(p7).tolist()
    # 7 weights (a pre-training's): divided before the merge, the same here with equal background weights
    w7 = [0.01, 0.5, 0.5, 0.01, 0.01, 0.01, 0.01]
    assert debiased_labels(p7, w7, 0.5).tolist() == [0, 1, 2, 0]
    merged = np.stack([p7[:, [0, 3, 4, 5, 6]].sum(1), p7[:, 1], p7[:, 2]], 1)   # (N, 3) merged scores
    assert debiased_labels(merged, w3, 0.5).tolist() == [0, 1, 2, 0]
    with pytest.raises(ValueError, match="3 or 7"):
        debiased_labels(p7, [1.0, 1.0], 0.5)
    with pytest.raises(ValueError, match="3 or 7"):
        debiased_labels(merged, w7, 0.5)


def test_completed_labels_grow_a_short_region_to_the_defined_length_and_keep_a_long_one():
    """A duct whose debiased region covers 40 mm (p_target / p_background 19 > sqrt(50)) between milder
    target points (ratio 4: target at power 0.25, whose bar is 50 ** 0.25 = 2.7, not at 0.5) is grown to
    60 mm inside those; an artery region already 65 mm long, and the background, are left alone."""
    duct, s_d = _tube(121, 0.12)
    art, s_a = _tube(121, 0.12, y=0.03, seed=1)
    P = np.vstack([duct, art])
    p = np.zeros((len(P), 3))
    p[:, 0] = 0.9
    p[:, 1] = p[:, 2] = 0.05
    strong = np.r_[(s_d >= 0.040) & (s_d <= 0.080), np.zeros(len(art), bool)]
    mild = np.r_[((s_d >= 0.020) & (s_d < 0.040)) | ((s_d > 0.080) & (s_d <= 0.110)), np.zeros(len(art), bool)]
    p[strong] = [0.05, 0.95, 0.0]
    p[mild] = [0.2, 0.8, 0.0]
    long_art = np.r_[np.zeros(len(duct), bool), (s_a >= 0.030) & (s_a <= 0.095)]
    p[long_art] = [0.05, 0.0, 0.95]
    w3 = [0.01, 0.5, 0.5]
    seed = debiased_labels(p, w3, 0.5)
    assert np.array_equal(seed == 1, strong)          # the region before: 40 mm
    out = completed_labels(P, p, w3)
    s_all = np.r_[s_d, s_a]
    grown = out == 1
    assert np.all(grown[strong]) and not np.any(grown & ~(strong | mild))   # inside the candidates only
    assert 0.058 <= np.ptp(s_all[grown]) <= 0.061                               # the defined 60 mm
    assert np.array_equal(out == 2, long_art) and np.array_equal(out == 0, ~(grown | long_art))
    # nothing to grow into: the region stays as it is
    p_no = p.copy()
    p_no[mild] = [0.9, 0.05, 0.05]
    assert np.array_equal(completed_labels(P, p_no, w3), debiased_labels(p_no, w3, 0.5))
    with pytest.raises(ValueError, match="one row per point"):
        completed_labels(P[:10], p, w3)
