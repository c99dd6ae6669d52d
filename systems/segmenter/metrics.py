"""Segmentation metrics per cloud: IoU, mIoU, target mIoU and the any-identity assignment.

IoU rule (docs/architecture.md "Metrics"): IoU is computed **per cloud**; a class absent from both the
prediction and the reference of a cloud is **ignored** (NaN, left out of that cloud's mean). A cloud's
mIoU is the mean over the remaining classes {0, 1, 2} (3-label view), its target mIoU the mean over the
remaining classes of {1, 2}; dataset figures are means over clouds. ``lapclip evaluate``
(diagrams/experiments/evaluate.py) and the trainer's validation both use these.
"""

from __future__ import annotations

import math

import numpy as np


def cloud_iou(pred, ref, num_classes: int = 3) -> np.ndarray:
    """Per-class IoU of one cloud, NaN for a class absent from both prediction and reference.

    Args:
        pred, ref: (N,) integer labels.
    Returns:
        (num_classes,) float64.
    """
    pred = np.asarray(pred, np.int64).ravel()
    ref = np.asarray(ref, np.int64).ravel()
    out = np.full(num_classes, np.nan)
    for c in range(num_classes):
        p, r = pred == c, ref == c
        union = np.count_nonzero(p | r)
        if union:
            out[c] = np.count_nonzero(p & r) / union
    return out


def nanmax(a: float, b: float) -> float:
    return float(np.nanmax([a, b])) if np.isfinite([a, b]).any() else float("nan")


def nanmean(x) -> float:
    x = np.asarray(x, float)
    x = x[np.isfinite(x)]
    return float(x.mean()) if len(x) else float("nan")


def cloud_miou(pred, ref, num_classes: int = 3, target_classes=(1, 2)) -> tuple[float, float]:
    """(mIoU, target mIoU) of one cloud with the ignore-empty rule (NaN when nothing is left)."""
    iou = cloud_iou(pred, ref, num_classes)
    return nanmean(iou), nanmean(iou[list(target_classes)])


def dataset_miou(preds, refs, num_classes: int = 3, target_classes=(1, 2)) -> dict:
    """Mean over clouds of the per-cloud figures, plus the reference's pooled convention."""
    per = [cloud_miou(p, r, num_classes, target_classes) for p, r in zip(preds, refs)]
    inter = np.zeros(num_classes)
    union = np.zeros(num_classes)
    for p, r in zip(preds, refs):
        p = np.asarray(p, np.int64).ravel()
        r = np.asarray(r, np.int64).ravel()
        for c in range(num_classes):
            inter[c] += np.count_nonzero((p == c) & (r == c))
            union[c] += np.count_nonzero((p == c) | (r == c))
    pooled = np.where(union > 0, inter / np.maximum(union, 1), 0.0)
    return {"miou": nanmean([m for m, _ in per]), "target_miou": nanmean([t for _, t in per]),
            "pooled_miou": float(pooled.mean()), "pooled_target_miou": float(pooled[list(target_classes)].mean())}


def swap_identity(labels) -> np.ndarray:
    """Labels with the two target classes exchanged (1 <-> 2): the other assignment of the predicted
    target regions to the true vessels."""
    lab = np.asarray(labels).copy()
    one, two = lab == 1, lab == 2
    lab[one], lab[two] = 2, 1
    return lab


def better_assignment(plain: list[dict], swapped: list[dict]) -> list[dict]:
    """Of one cloud's two per-target score lists (prediction as is / identities swapped), the one with
    more successes, then more splines found, then the lower summed chamfer (as is on a tie).

    The swapped list's entries are re-keyed to the true vessel they were scored against, so each entry
    still describes one true target region.
    """
    def key(ts):
        ch = [t["chamfer_mm"] for t in ts if t.get("chamfer_mm") is not None and math.isfinite(t["chamfer_mm"])]
        return (sum(bool(t["success"]) for t in ts), sum(bool(t["found"]) for t in ts),
                -(sum(ch) if ch else float("inf")))
    return swapped if key(swapped) > key(plain) else plain
