"""Perception metrics on a dataset (``lapclip evaluate``).

The IoU rule and the per-cloud metrics are in ``lapclip.systems.segmenter.metrics``; the reference code
instead pooled points per batch and scored an empty class 0; ``pooled_*`` figures are reported too.

Spline metrics (spline_found_rate, chamfer_mm, success_rate, per_target) come from
``lapclip.systems.localizer.metrics.localize_and_score``.
"""

from __future__ import annotations

import json
import logging
import math
import time
from pathlib import Path

import numpy as np

from lapclip.diagrams.experiments.figures import plot_cloud, save_figure
from lapclip.systems.segmenter.metrics import (
    better_assignment,
    cloud_miou,
    dataset_miou,
    nanmax,
    nanmean,
    swap_identity,
)
from lapclip.systems.types import to_three_labels

log = logging.getLogger(__name__)


def _null(x):
    return None if x is None or (isinstance(x, float) and not math.isfinite(x)) else x


def draw_predictions(clouds: list[tuple[str, np.ndarray, np.ndarray, np.ndarray]], out) -> Path:
    """A PNG with one column per cloud: ground truth above, prediction below (3 labels), both seen from
    the camera and zoomed onto the target regions. ``clouds``: (name, points (N, 3), ref, pred)."""
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    from matplotlib.patches import Patch

    from lapclip.systems.viz.common import CLASS_COLORS_RGB

    colours = CLASS_COLORS_RGB[[0, 1, 2]]
    fig, axes = plt.subplots(2, len(clouds), figsize=(2.6 * len(clouds), 5.2), dpi=90, squeeze=False)
    for j, (name, pts, ref, pred) in enumerate(clouds):
        sel = np.isin(ref, (1, 2)) | np.isin(pred, (1, 2))
        focus = pts[sel] if sel.any() else pts
        lo, hi = focus.min(0) - 0.02, focus.max(0) + 0.02
        box = np.all((pts[:, :2] >= lo[:2]) & (pts[:, :2] <= hi[:2]), axis=1)
        p = pts[box]
        tm = cloud_miou(pred, ref)[1]
        for i, (lab, title) in enumerate(((ref[box], f"{name}\nground truth"),
                                          (pred[box], f"prediction (target IoU {tm:.2f})"))):
            plot_cloud(axes[i, j], p, colours[lab], title, 3, 7)
    names = ("background", "target duct", "target artery")
    fig.legend(handles=[Patch(color=colours[c], label=names[c]) for c in range(3)], loc="lower center",
               ncol=3, fontsize=7, frameon=False)
    fig.tight_layout(rect=(0, 0.04, 1, 1))
    return save_figure(fig, out)


def check_one_dataset(data_dir) -> None:
    """Refuse a folder whose manifests describe more than one dataset (kind, seed, version, family);
    the samples themselves are checked as they are read (``_same_dataset``)."""
    ids = set()
    for m in sorted(Path(data_dir).glob("manifest*.json")):
        try:
            d = json.loads(m.read_text())
        except (OSError, ValueError):
            continue
        ids.add((d.get("kind"), d.get("seed"), d.get("generator_version"), d.get("family")))
    if len(ids) > 1:
        raise ValueError(f"{data_dir}: holds more than one dataset ({sorted(map(str, ids))[:2]}); "
                         "evaluate one dataset per folder")


def _same_dataset(data_dir, first: tuple | None, sample: dict, path) -> tuple:
    """(kind, generator version) of the first sample; ValueError when a later one differs."""
    key = (str(sample.get("kind", "")), str(sample.get("generator_version", "")))
    if first is None:
        return key, Path(path).name
    if key != first[0]:
        raise ValueError(f"{data_dir}: mixes datasets ({first[1]}: {first[0]}, {Path(path).name}: {key}); "
                         "evaluate one dataset per folder")
    return first


def evaluate_dataset(data_dir, *, weights=None, segmenter=None, limit: int = 0, spline_metrics: bool = True,
                     progress: bool = False, figure=None, figure_clouds: int = 5) -> dict:
    """Segment every sample of a folder and compute the docs/architecture.md evaluate JSON.

    Args:
        data_dir: folder of sample_*.npz files.
        weights: checkpoint (default: the shipped weights); ignored when ``segmenter`` is given.
        segmenter: an object with ``segment(points_C) -> Segmentation`` (e.g. Segmenter, OracleSegmenter).
        limit: evaluate only the first ``limit`` clouds (0 = all).
        spline_metrics: also run the localizer's scoring (found rate, chamfer, success).
        figure: if given, a PNG of the first ``figure_clouds`` clouds, ground truth vs prediction.
    Returns:
        {"n_clouds", "miou", "target_miou", "spline_found_rate", "chamfer_mm", "success_rate",
         "target_miou_any_identity", "success_rate_any_identity" (per cloud the better of the two
         assignments of the predicted target regions to the true vessels, each figure its own),
         "per_target", plus "pooled_miou", "pooled_target_miou", "segmenter_ms_mean", "model_id"}.
    """
    from lapclip.systems.pointcloud.samples import load_sample, sample_paths
    from lapclip.systems.segmenter.segmenter import Segmenter

    paths = sample_paths(data_dir)
    if not paths:
        raise FileNotFoundError(f"{data_dir}: no sample_*.npz files")
    check_one_dataset(data_dir)
    if limit:
        paths = paths[:limit]
    seg = segmenter or Segmenter(weights=weights)
    score = None
    if spline_metrics:
        try:
            from lapclip.systems.localizer.metrics import localize_and_score as score
        except ImportError:
            log.warning("lapclip.systems.localizer.metrics not available: spline metrics left null")
    preds, refs, per_target, times, shown = [], [], [], [], []
    any_tm, any_targets = [], []
    it = paths
    if progress:
        from tqdm import tqdm
        it = tqdm(paths, desc="evaluate", unit="cloud")
    model_id = ""
    first = None
    for path in it:
        sample = load_sample(path)
        first = _same_dataset(data_dir, first, sample, path)
        t0 = time.perf_counter()
        result = seg.segment(sample["points"], labels=sample["labels"]) if getattr(seg, "needs_labels", False) \
            else seg.segment(sample["points"])
        times.append(time.perf_counter() - t0)
        model_id = result.model_id
        ref = to_three_labels(sample["labels"])
        pred = result.labels if result.ok else np.zeros(len(ref), np.uint8)
        preds.append(pred)
        refs.append(ref)
        if figure is not None and len(shown) < figure_clouds:
            shown.append((Path(path).name, np.asarray(sample["points"]), ref, pred))
        any_tm.append(nanmax(cloud_miou(pred, ref)[1], cloud_miou(swap_identity(pred), ref)[1]))
        if score is not None:
            plain = [dict(t) for t in score(sample["points"], pred, sample)]
            swapped = [dict(t) for t in score(sample["points"], swap_identity(pred), sample)]
            any_targets += better_assignment(plain, swapped)
            for t in plain:
                t["sample"] = Path(path).name
                per_target.append({k: (_null(v) if isinstance(v, float) else v) for k, v in t.items()})
    if figure is not None and shown:
        draw_predictions(shown, figure)
    m = dataset_miou(preds, refs)
    out = {"n_clouds": len(paths), "miou": _null(m["miou"]), "target_miou": _null(m["target_miou"]),
           "spline_found_rate": None, "chamfer_mm": None, "success_rate": None,
           "target_miou_any_identity": _null(nanmean(any_tm)), "success_rate_any_identity": None,
           "per_target": per_target,
           "pooled_miou": m["pooled_miou"], "pooled_target_miou": m["pooled_target_miou"],
           "iou_rule": "per cloud; a class absent from prediction and reference is ignored",
           "segmenter_ms_mean": 1e3 * float(np.mean(times)), "model_id": model_id}
    if score is not None:
        scored = [t for t in per_target if t.get("reference_found", True)]
        if scored:
            out["spline_found_rate"] = float(np.mean([bool(t["found"]) for t in scored]))
            ch = [t["chamfer_mm"] for t in scored if t.get("chamfer_mm") is not None]
            out["chamfer_mm"] = float(np.mean(ch)) if ch else None
            out["success_rate"] = float(np.mean([bool(t["success"]) for t in scored]))
        scored_any = [t for t in any_targets if t.get("reference_found", True)]
        if scored_any:
            out["success_rate_any_identity"] = float(np.mean([bool(t["success"]) for t in scored_any]))
    return out


def write_json(path, data: dict) -> Path:
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_text(json.dumps(data, indent=2) + "\n")
    return path
