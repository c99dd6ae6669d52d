"""Target-region decoding: from per-point 7-class probabilities to one contiguous target region per vessel.

A target region is defined along its vessel (docs/architecture.md "Classes": the cystic duct / artery within
30 mm of its middle, measured along the vessel), so it is one tube segment of known length. Per-point
argmax ignores that: measured on 72 held-out phantom clouds, the network's argmax regions were mostly
pure but often short (ends labelled as the non-target part of the vessel), and a short region moves the
fitted spline's ends by millimetres. The region decoder keeps the network's evidence and imposes the
definition:

1. Vessel identity per point: argmax over {background (0, 3, 4), duct (1 + 5), artery (2 + 6)}.
2. Per vessel, the connected component (points linked closer than ``gap_m``) holding most points the
   network calls target (p_target > p_non-target) is the vessel; target-labelled points elsewhere are
   dropped (stray points on fat or on the other vessel).
3. Arc length along that component (:func:`vessel_arc_length`: a coarse centreline through 6 mm voxel
   means, ordered along their minimum spanning tree).
4. The target region is the window of ``length_m`` along the arc length that maximizes the summed
   log-odds log(p_target / p_non-target) of its points: one contiguous segment, as long as defined,
   placed where the network's evidence is.
5. Of the window's points, those the network holds possible tissue rather than target
   (p_target <= ``tissue_odds`` x p(background + gallbladder + fat)) are left out: fat or liver
   touching the vessel would pull the fitted spline off the vessel.

``place="middle"`` (``--decode middle``) puts the window on the middle of the predicted vessel instead of
where the target evidence is: the definition applied to the vessel's geometry, for a network whose idea of
the target comes from other phantoms. On ground-truth labels the middle of the visible vessel lies within
6 mm of the true target centre on all 72 rodlet validation targets (11 mm on our own family). Measured
(2026-12-16, success / target mIoU, any-identity where marked): ``ptnet_phantom.pt`` zero-shot on the rodlet
validation set 58.3 % / 0.651 any-identity against 47.2 % / 0.601 with "region", but on the rodlet test set
42.4 % / 0.535 against 43.1 % / 0.516; on our own validation set 95.8 % / 0.806 against 100 % / 0.834; the
rodlet fine-tuned network (README) 87.5 % / 0.795 against 86.1 % / 0.790 on validation. So "region" stays
the default of pre-trained checkpoints. Each checkpoint records its own decoding (train.DEFAULT_DECODE):
fine-tuned ones "debiased" (:func:`debiased_labels`), ``ptnet_wide.pt`` "middle" (its card: with the
localizer's refit, 88.9 % any-identity on the rodlet validation set against 63.9 % for region).

When a vessel has fewer than ``min_points`` vessel points or no target evidence, that vessel keeps the
network's argmax labels (the localizer then reports why no spline). Only a
7-class network carries the vessel classes; a 3-output network is not decoded.

Measured on 36 validation phantom clouds (`lapclip generate --kind phantom --count 36 --seed 51`,
disjoint from training and test), where the settings were chosen (not on the test set). Epoch-6
checkpoint of the v2 run: argmax target mIoU 0.64, localizer success 49 %; steps 1-4 0.72 / 82 %;
component gap 6 / 10 / 15 / 25 mm: success 68 / 75 / 82 / 85 %; centreline voxel 3 / 6 / 9 / 12 mm:
67 / 82 / 82 / 81 %. Epoch 24: argmax 0.76 / 89 %, steps 1-4 0.80 / 86 %, with step 5 at
tissue_odds 1 / 3 / 10 / 30: 0.80 / 89 %, 0.80 / 92 %, 0.78 / 88 %, 0.75 / 75 %. ~3 ms per cloud.
"""

from __future__ import annotations

import numpy as np

from lapclip.systems.geometry import (
    TARGET_LENGTH_M,
    bin_nodes,
    extend_ends,
    gap_components,
    order_along_curve,
    project_onto_polyline,
    voxel_means,
)

# Class ids (docs/architecture.md): target and non-target part of each vessel.
_TARGET = {1: 1, 2: 2}
_NON_TARGET = {1: 5, 2: 6}
_BACKGROUND = (0, 3, 4)
_EPS = 1e-6


def merged_labels(probs7: np.ndarray) -> np.ndarray:
    """(N,) uint8 argmax of the probability-merged 3-way scores (background = 0, 3, 4, 5, 6)."""
    p = np.asarray(probs7, np.float64)
    merged = np.stack([p[:, [0, 3, 4, 5, 6]].sum(1), p[:, 1], p[:, 2]], 1)
    return merged.argmax(1).astype(np.uint8)


def debiased_labels(probs7: np.ndarray, class_weights, power: float = 0.5) -> np.ndarray:
    """(N,) uint8 labels {0, 1, 2}: the argmax of the merged 3-way probabilities divided by the training's
    class weights to the ``power`` ("debiased" decoding).

    A network trained with class-weighted cross entropy (weights ~ 1 / frequency: the paper's) learns
    posteriors tilted towards the up-weighted classes by the weights' ratio; its plain argmax then calls
    too many points target. The fine-tuned rodlet networks' argmax regions measured 79 mm median
    (reference 59 mm) on the validation set: high chamfer success (the chamfer runs from the reference to
    the prediction, so extra length is never penalised) but a target mIoU near 0.70. Dividing by
    w**power undoes part of that tilt (power 1: all of it, in theory; the networks' probabilities are not
    calibrated that well). Chosen on the rodlet validation set (36 clouds, seed 51) over four fine-tuned
    networks (success / target mIoU): power 0 (argmax) 94.4-98.6 % / 0.645-0.703, 0.25 95.8-98.6 % /
    0.675-0.740, **0.5 95.8-98.6 % / 0.711-0.773**, 1.0 73.6-91.7 % / 0.717-0.756.

    Args:
        probs7: (N, 7) probabilities (decoder_probabilities), or (N, 3) merged ones. class_weights: the
            checkpoint's, 3 (the fine-tuning labels) or 7 (a pre-training's classes, with 7 columns) values.
            power: >= 0.
    """
    p = np.asarray(probs7, np.float64)
    w = np.asarray(class_weights, np.float64).ravel()
    if len(w) not in (3, 7) or (len(w) == 7 and p.shape[1] != 7):
        raise ValueError(f"class_weights must hold 3 or 7 (for 7 columns) values, got {len(w)}")
    if len(w) == 7:
        p = p / w ** power
    merged = p if p.shape[1] == 3 else np.stack([p[:, [0, 3, 4, 5, 6]].sum(1), p[:, 1], p[:, 2]], 1)
    if len(w) == 3:
        merged = merged / w ** power
    return merged.argmax(1).astype(np.uint8)


def completed_labels(points: np.ndarray, probs7: np.ndarray, class_weights, *, power: float = 0.5,
                     grow_power: float = 0.25, length_m: float = TARGET_LENGTH_M, gap_m: float = 0.015,
                     min_points: int = 15) -> np.ndarray:
    """(N,) uint8 labels {0, 1, 2}: the debiased labels, each vessel's region grown to the target length
    where it is shorter ("completed" decoding, the fine-tuning default).

    A fine-tuned (3-label) network has no vessel classes left to place a window with, and its debiased
    regions fall short at an end: on the rodlet validation splits the misses of four fine-tuned networks
    were mostly regions that stopped 10-25 mm before one end of the 60 mm reference. Here the points that
    a milder debiasing (``grow_power``) calls that vessel's target, linked (``gap_m``) to the component
    holding most of the region, are candidates; of them, the window of ``length_m`` along the vessel
    (:func:`vessel_arc_length`) that holds the most region points and then the most candidates becomes
    the region (with the region's own points). A region already as long as the definition (1st to 99th
    percentile of its arc length) is kept as it is. Chosen on the rodlet validation splits (seeds 51 and
    52, 216 targets) over four fine-tuned networks (`lapclip evaluate`): success debiased -> completed
    98.6 -> 98.6, 96.3 -> 98.1, 94.9 -> 97.2, 88.9 -> 94.4 % (0 / +4 / +5 / +12 targets); on cached
    probabilities grow power 0.25 was never below debiased, grow power 0 (plain argmax) once one target.

    Args:
        points: (N, 3) metres. probs7: (N, 7) probabilities or (N, 3) merged ones. class_weights: as
            :func:`debiased_labels`. power: the region's debiasing; grow_power: the candidates' (<= power).
    """
    P = np.asarray(points, np.float64).reshape(-1, 3)
    seed = debiased_labels(probs7, class_weights, power)
    if len(seed) != len(P):
        raise ValueError(f"probs7 must have one row per point ({len(P)}), got {len(seed)}")
    cand = debiased_labels(probs7, class_weights, grow_power)
    out = seed.copy()
    for v in (1, 2):
        region = seed == v
        idx = np.flatnonzero((cand == v) | region)
        if region.sum() < min_points:
            continue
        comp = gap_components(P[idx], gap_m)[1]
        member = idx[comp == np.bincount(comp[region[idx]]).argmax()]
        s = vessel_arc_length(P[member])
        inside = region[member]
        lo, hi = np.percentile(s[inside], [1.0, 99.0])
        if hi - lo >= length_m:
            continue
        # most region points first (weight > any candidate count), then most candidates
        out[member[best_window(s, len(member) * inside + 1.0, length_m)]] = v
    return out


def best_window(s: np.ndarray, score: np.ndarray, length: float) -> np.ndarray:
    """(K,) indices of the points inside the window of arc length ``length`` over ``s`` that maximizes the
    summed ``score``. Candidate windows start at a point or end at one (so on a vessel shorter than the
    window the best prefix or suffix wins); ties go to the earliest start."""
    order = np.argsort(s, kind="stable")
    ss = s[order]
    cum = np.concatenate([[0.0], np.cumsum(score[order])])
    n = np.arange(len(ss))
    lo = np.r_[n, np.searchsorted(ss, ss - length, side="left")]   # windows [s_i, s_i + L], [s_j - L, s_j]
    hi = np.r_[np.searchsorted(ss, ss + length, side="right"), n + 1]
    k = int(np.lexsort((lo, -(cum[hi] - cum[lo])))[0])
    return order[lo[k]:hi[k]]


def vessel_arc_length(P: np.ndarray, spacing: float = 0.009) -> np.ndarray:
    """(N,) arc-length coordinate of the points of one vessel (N, 3) along a coarse centreline, m.

    The centreline: means of the points in ``spacing`` voxels (about on the axis of a 5 mm tube),
    ordered along their minimum-spanning-tree diameter path and averaged in arc-length bins
    (lapclip.systems.geometry's order_along_curve and bin_nodes, as the localizer's skeleton). A few
    milliseconds for a whole vessel, where the localizer's Laplacian contraction costs ~10 ms; the window
    only needs the arc length to ~1 mm.
    """
    C = voxel_means(P, spacing)
    if len(C) >= 4:
        s_c, _ = order_along_curve(C)
        rough = bin_nodes(C, s_c, spacing)
        if len(rough) >= 2:
            # The voxel means zig-zag across the tube (a voxel boundary can split its width), which
            # inflates the path's length by a few %: re-bin all points at twice the spacing along the
            # rough path (means over whole cross-sections), then prolong the ends to the last points.
            s0, _ = project_onto_polyline(P, rough)
            nodes = bin_nodes(P, s0, 2 * spacing)
            nodes = extend_ends(nodes, P, s0 - s0.min(), 2 * spacing)
            return project_onto_polyline(P, nodes)[0]
    axis = np.linalg.svd(P - P.mean(0), full_matrices=False)[2][0]
    return (P - P.mean(0)) @ axis


def decode_target_regions(points: np.ndarray, probs7: np.ndarray, *, length_m: float = TARGET_LENGTH_M,
                          gap_m: float = 0.015, tissue_odds: float = 3.0,
                          min_points: int = 15, place: str = "region") -> tuple[np.ndarray, list[str]]:
    """Labels {0, 1, 2} with one contiguous target region per vessel (module docstring).

    Args:
        points: (N, 3) metres, any frame. probs7: (N, 7) per-class probabilities.
        length_m: target-region length along the vessel. gap_m: component linking distance.
        tissue_odds: window points whose target probability is below this multiple of their
            background + gallbladder + fat probability are left out (tissue touching the vessel).
        min_points: fewer vessel points keep the network's labels for that vessel.
        place: "region": the window where the summed target log-odds is largest (step 4); "middle": the
            window centred on the middle of the vessel's arc length (its 1st to 99th percentile), the
            definition of a target region applied to the whole predicted vessel.
    Returns:
        (labels (N,) uint8, notes: one line per vessel that fell back to the argmax labels).
    """
    P = np.asarray(points, np.float64).reshape(-1, 3)
    p = np.asarray(probs7, np.float64)
    if p.shape != (len(P), 7):
        raise ValueError(f"probs7 must be ({len(P)}, 7), got {p.shape}")
    argmax = merged_labels(p)
    out = np.zeros(len(P), np.uint8)
    identity = np.stack([p[:, _BACKGROUND].sum(1), p[:, 1] + p[:, 5], p[:, 2] + p[:, 6]], 1).argmax(1)
    notes = []
    for v in (1, 2):
        idx = np.flatnonzero(identity == v)
        log_odds = np.log(p[idx, _TARGET[v]] + _EPS) - np.log(p[idx, _NON_TARGET[v]] + _EPS)
        target = log_odds > 0
        if len(idx) < min_points or not target.any():
            out[argmax == v] = v
            notes.append(f"label {v}: {len(idx)} vessel points, {int(target.sum())} target; argmax labels kept")
            continue
        comp = gap_components(P[idx], gap_m)[1]
        counts = np.bincount(comp[target], minlength=comp.max() + 1)
        sizes = np.bincount(comp)
        best = int(np.lexsort((-sizes, -counts))[0])  # most target points, then the larger component
        member = np.flatnonzero(comp == best)
        s = vessel_arc_length(P[idx[member]])
        if place == "middle":
            lo, hi = np.percentile(s, [1.0, 99.0])
            win = member[np.abs(s - 0.5 * (lo + hi)) <= 0.5 * length_m]
        else:
            win = member[best_window(s, log_odds[member], length_m)]
        # (placed by the vessel's geometry, "middle" holds a window point to the whole vessel's probability)
        mine = p[idx[win], _TARGET[v]] + (p[idx[win], _NON_TARGET[v]] if place == "middle" else 0.0)
        win = win[mine > tissue_odds * p[idx[win]][:, _BACKGROUND].sum(1)]
        out[idx[win]] = v
    return out, notes
