"""``lapclip ablate TABLE``: the seed paper's ablation tables, re-run on our data.

Every run is the 60-cloud fine-tuning workflow ("Adapt to your phantom"): fine-tune on ``--ft-data``
(3-label clouds), evaluate on ``--test-data`` (the held-out phantom family), over ``--seeds N``
fine-tuning seeds. A variant changes one thing (TABLES below). Variants that need their own
pre-training (no additional classes, data size) get one pre-training each, on ``--synthetic`` (seed
0, ``--pretrain-epochs``), recorded with its time in OUT/pretrain/<name>/.

Runs are resumable and skip what is done (OUT/<table>/<variant>/seed<k>/metrics.json); ``--shard i/n``
takes every n-th (variant, seed) run, so a cluster job array can spread them; ``--collect`` builds the
table from what the shards wrote: OUT/<table>/table.json, table.md (mean and 95 % interval, Student t,
per metric) and table.png.

TABLE:
- ``merging``: pretrained only (no fine-tuning), logit merging, probability merging, no additional
  classes (3-class pre-training), no pre-training (fine-tuning from random weights).
- ``augmentation``: all (the fine-tuning set plus RandomPatches), w/o shear/stretch, w/o VariableJitter,
  w/o RandomPatches, none.
- ``depth``: fine-tune the head and 1, 2, 3 up stages, or the whole network.
- ``data-size``: pre-training on 10 / 50 / 100 % of the synthetic set.
- ``regression``: the segmentation pipeline (logit merging, splines, targets) against the target-point
  regression network (systems/segmenter/regression.py: six targets regressed directly, symmetric chamfer
  loss), both scored by the distance of each of the six true targets to the nearest predicted one of its
  vessel, success below 1 mm (``target_success_rate``, ``target_error_mm``: the median).

``lapclip ablate summary --collect`` draws every table on disk in one figure (OUT/summary.png, or
``--figure PATH``): success per variant with its 95 % interval beside the paper's figure.
"""

from __future__ import annotations

import dataclasses
import json
import math
import time
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from lapclip.diagrams.experiments.figures import save_figure

METRICS = ("miou", "target_miou", "spline_found_rate", "chamfer_mm", "success_rate",
           "target_miou_any_identity", "success_rate_any_identity", "target_success_rate", "target_error_mm")


@dataclass(frozen=True)
class Variant:
    """One row of a table: what differs from the default fine-tuning."""

    name: str
    finetune: bool = True                 # False: evaluate the initial weights as they are
    merge: str = "logit"
    up_stages: int = 3
    augment: dict = field(default_factory=dict)   # AugmentConfig field overrides on finetune_augment()
    pretrain: str = "shared"              # "shared" (--init) | "none" (random) | "3class" | "data:<fraction>"
    method: str = "segmentation"          # "segmentation" (+ splines) | "regression" (the six targets directly)

    @property
    def slug(self) -> str:
        return "".join(c if c.isalnum() else "-" for c in self.name.lower()).strip("-")


_RP = {"max_patches": 30, "max_patch_points": 200}
TABLES = {
    "merging": [Variant("pretrained only", finetune=False), Variant("logit merging"),
                Variant("probability merging", merge="probability"),
                Variant("no additional classes", pretrain="3class"), Variant("no pre-training", pretrain="none")],
    "augmentation": [Variant("all", augment=_RP),
                     Variant("w/o shear-stretch", augment=dict(_RP, shear=0.0, stretch=0.0)),
                     Variant("w/o VariableJitter", augment=dict(_RP, variable_jitter=False)),
                     Variant("w/o RandomPatches", augment={"max_patches": 0, "max_patch_points": 0}),
                     Variant("none", augment={"max_patches": 0, "max_patch_points": 0, "rotate_deg": 0.0,
                                              "shear": 0.0, "stretch": 0.0, "jitter_m": 0.0})],
    "depth": [Variant("1 up stage", up_stages=1), Variant("2 up stages", up_stages=2),
              Variant("3 up stages", up_stages=3), Variant("whole network", up_stages=-1)],
    "data-size": [Variant("10 %", pretrain="data:0.1"), Variant("50 %", pretrain="data:0.5"),
                  Variant("100 %", pretrain="data:1.0")],
    "regression": [Variant("segmentation + splines"), Variant("target-point regression", method="regression",
                                                              augment={"max_patches": 0, "max_patch_points": 0,
                                                                       "rotate_deg": 0.0, "shear": 0.0,
                                                                       "stretch": 0.0, "jitter_m": 0.0})],
}


# The seed paper's success rates per row (its ablation tables and text; real phantom, 20 seeds), shown
# beside ours in table.md. Its augmentation table varies the pre-training augmentations (RandomPatches
# "is never enabled during fine-tuning"); ours varies the fine-tuning ones (see the README).
PAPER_SUCCESS = {
    "merging": {"pretrained only": None, "logit merging": 0.949, "probability merging": 0.414,
                "no additional classes": 0.633, "no pre-training": 0.076},
    "augmentation": {"all": 0.949, "w/o shear-stretch": 0.811, "w/o VariableJitter": 0.625,
                     "w/o RandomPatches": 0.588, "none": 0.168},
    "depth": {"1 up stage": 0.022, "2 up stages": 0.081, "3 up stages": 0.949, "whole network": 0.593},
    "data-size": {"10 %": 0.607, "50 %": 0.882, "100 %": 0.949},
    "regression": {"segmentation + splines": None, "target-point regression": 0.01},
}


class AblateError(ValueError):
    """A user mistake (one line)."""


@dataclass
class AblateSettings:
    table: str
    out: Path
    ft_data: Path
    test_data: Path
    init: Path
    synthetic: Path | None = None
    pretrain_init: Path | None = None
    seeds: int = 5
    epochs: int = 30
    pretrain_epochs: int = 4
    points: int = 7000
    threads: int = 2
    max_steps: int = 0
    device: str = "auto"
    pretrain_points: int = 5500


def runs_of(table: str, seeds: int) -> list[tuple[Variant, int]]:
    """All (variant, seed) runs of a table, in a fixed order (shards take every n-th)."""
    if table not in TABLES:
        raise AblateError(f"unknown table {table!r} (choose from {', '.join(TABLES)})")
    return [(v, s) for v in TABLES[table] for s in range(seeds)]


def _train_config(st: AblateSettings, variant: Variant, seed: int, num_classes: int):
    from lapclip.systems.segmenter.config import TrainConfig, finetune_augment

    aug = dataclasses.replace(finetune_augment(), **variant.augment)
    return TrainConfig(stage="finetune", epochs=st.epochs, points=st.points, seed=seed, merge_mode=variant.merge,
                       finetune_up_stages=-1 if variant.pretrain == "none" else variant.up_stages,
                       threads=st.threads, max_steps_per_epoch=st.max_steps, augment=aug,
                       num_classes=num_classes, tta=1)  # one pass: the tables' protocol and cost


def pretrained(st: AblateSettings, variant: Variant) -> tuple[Path | None, int]:
    """(initial weights, their class count) of a variant; its own pre-training is run once and reused."""
    from lapclip.systems.segmenter.checkpoint import read_checkpoint

    if variant.pretrain == "shared":
        return st.init, int(read_checkpoint(st.init)["num_classes"])
    if variant.pretrain == "none":
        return None, 7
    if st.synthetic is None:
        raise AblateError(f"variant '{variant.name}' needs its own pre-training: give --synthetic DIR")
    from lapclip.systems.pointcloud.samples import sample_paths
    from lapclip.systems.segmenter.checkpoint import with_new_head
    from lapclip.systems.segmenter.config import TrainConfig, finetune_augment
    from lapclip.systems.segmenter.training.trainer import train

    name = variant.pretrain.replace(":", "-")
    out = st.out / "pretrain" / name
    classes = 3 if variant.pretrain == "3class" else 7
    if not (out / "done.json").exists():
        data = st.synthetic
        if variant.pretrain.startswith("data:"):
            frac = float(variant.pretrain.split(":")[1])
            paths = sample_paths(st.synthetic)
            subset = out / "data"
            subset.mkdir(parents=True, exist_ok=True)
            for p in paths[: max(2, int(round(frac * len(paths))))]:   # the first fraction (seeded set)
                link = subset / p.name
                if not link.exists():
                    link.symlink_to(p.resolve())
            data = subset
        t0 = time.perf_counter()
        init = None
        if st.pretrain_init is not None:   # the same warm start as the shared pre-training; new head if 3 classes
            init = out / "init.pt"
            if not init.exists():
                with_new_head(st.pretrain_init, classes, init)
        # The shared pre-training's second stage (ptnet_synthetic.md): the fine-tuning augmentations.
        cfg = TrainConfig(stage="pretrain", epochs=st.pretrain_epochs, points=st.pretrain_points, seed=0,
                          threads=st.threads, max_steps_per_epoch=st.max_steps, num_classes=classes,
                          class_weight_power=0.5, augment=finetune_augment())
        train(cfg, data, out, init=init, resume=True, progress=False, device=st.device)
        (out / "done.json").write_text(json.dumps({"variant": variant.name, "seed": 0, "epochs": st.pretrain_epochs,
                                                   "points": st.pretrain_points, "classes": classes,
                                                   "init": None if st.pretrain_init is None else str(st.pretrain_init),
                                                   "wall_s": time.perf_counter() - t0, "data": str(data)}))
    return out / "model.pt", classes


def run_one(st: AblateSettings, variant: Variant, seed: int) -> dict:
    """One fine-tuning run and its evaluation (skipped when its metrics.json exists)."""
    from lapclip.diagrams.experiments.evaluate import evaluate_dataset
    from lapclip.systems.segmenter.config import SegmenterConfig
    from lapclip.systems.segmenter.segmenter import Segmenter
    from lapclip.systems.segmenter.training.trainer import train

    run = st.out / st.table / variant.slug / f"seed{seed}"
    done = run / "metrics.json"
    if done.exists():
        return json.loads(done.read_text())
    run.mkdir(parents=True, exist_ok=True)
    init, classes = pretrained(st, variant)
    t0 = time.perf_counter()
    cfg = _train_config(st, variant, seed, classes)
    weights = init
    log_last = None
    if variant.method == "regression":
        res = _run_regression(st, init, seed, run)
        log_last = res.pop("log")
    else:
        if variant.finetune:
            summary = train(cfg, st.ft_data, run, init=init, resume=True, progress=False, device=st.device)
            weights, log_last = run / "model.pt", summary["log"]
        segmenter = Segmenter(SegmenterConfig(threads=st.threads), weights=weights)
        res = evaluate_dataset(st.test_data, segmenter=segmenter)
        if st.table == "regression":
            res.update(_segmentation_target_errors(st.test_data, segmenter))
    out = {"table": st.table, "variant": variant.name, "seed": seed, "config": dataclasses.asdict(cfg),
           "finetuned": variant.finetune, "init": None if init is None else str(init), "last_epoch": log_last,
           "wall_s": time.perf_counter() - t0, **{k: res.get(k) for k in METRICS}}
    tmp = done.with_suffix(".tmp")
    tmp.write_text(json.dumps(out, indent=1))
    tmp.replace(done)
    return out


def _run_regression(st: AblateSettings, init, seed: int, run: Path) -> dict:
    from lapclip.diagrams.experiments.regression import evaluate_regressor, train_regressor
    from lapclip.systems.pointcloud.samples import load_sample, sample_paths

    r = train_regressor(st.ft_data, run, init=init, epochs=st.epochs, points=st.points, seed=seed,
                        threads=st.threads, max_steps=st.max_steps)
    res = evaluate_regressor(r["model"], [load_sample(p) for p in sample_paths(st.test_data)])
    return {**res, "log": r["log"][-1] if r["log"] else None}


def _segmentation_target_errors(test_data, segmenter) -> dict:
    """The segmentation pipeline scored as the regression is: the six targets, 1 mm."""
    from pydrake.math import RigidTransform

    from lapclip.diagrams.experiments.regression import (
        summarize_target_errors,
        target_errors,
        targets_C_from_labels,
        true_targets_C,
    )
    from lapclip.systems.pointcloud.samples import load_sample, sample_paths

    errs = []
    for p in sample_paths(test_data):
        s = load_sample(p)
        seg = segmenter.segment(s["points"])
        X_WC = RigidTransform(np.asarray(s["X_WC"], float).reshape(4, 4))
        labels = seg.labels if seg.ok else np.zeros(len(s["points"]), np.uint8)
        pred = targets_C_from_labels(np.asarray(s["points"], float), labels, X_WC)
        errs.append(target_errors(pred, true_targets_C(s)))
    return summarize_target_errors(errs)


def interval(values: list[float]) -> tuple[float, float]:
    """(mean, half-width of the 95 % Student-t interval); half-width NaN with fewer than 2 values."""
    vals = [v for v in values if v is not None and math.isfinite(v)]
    if not vals:
        return float("nan"), float("nan")
    m = sum(vals) / len(vals)
    if len(vals) < 2:
        return m, float("nan")
    from scipy import stats

    sd = math.sqrt(sum((v - m) ** 2 for v in vals) / (len(vals) - 1))
    return m, float(stats.t.ppf(0.975, len(vals) - 1) * sd / math.sqrt(len(vals)))


def collect(out: Path, table: str) -> dict:
    """table.json / table.md / table.png from the runs on disk."""
    rows = []
    per_variant = [[json.loads(p.read_text()) for p in sorted((out / table / v.slug).glob("seed*/metrics.json"))]
                   for v in TABLES[table]]
    # Only the metrics some run of this table has (the regression table adds two, has no mIoU for one row).
    metrics = [k for k in METRICS if any(r.get(k) is not None for runs in per_variant for r in runs)] or list(METRICS)
    for variant, runs in zip(TABLES[table], per_variant):
        row = {"variant": variant.name, "seeds": len(runs)}
        for k in metrics:
            row[k] = dict(zip(("mean", "ci95"), interval([r.get(k) for r in runs])))
        rows.append(row)
    result = {"table": table, "rows": rows}
    d = out / table
    d.mkdir(parents=True, exist_ok=True)
    lines = ["| variant | seeds | " + " | ".join(metrics) + " | paper's success |",
             "|---|---|" + "---|" * len(metrics) + "---|"]
    for r in rows:
        cells = [f"{r[k]['mean']:.3f} ± {r[k]['ci95']:.3f}" if math.isfinite(r[k]["mean"]) else "-" for k in metrics]
        paper = PAPER_SUCCESS.get(table, {}).get(r["variant"])
        r["paper_success"] = paper
        lines.append(f"| {r['variant']} | {r['seeds']} | " + " | ".join(cells)
                     + f" | {'-' if paper is None else paper} |")
    result["metrics"] = metrics
    (d / "table.json").write_text(json.dumps(result, indent=1))
    (d / "table.md").write_text("\n".join(lines) + "\n")
    try:
        import matplotlib
        matplotlib.use("Agg")
        import matplotlib.pyplot as plt

        fig, ax = plt.subplots(figsize=(1.6 * len(rows) + 2, 3.2))
        _success_bars(ax, table, rows)
        ax.set_ylabel("targets within 1 mm" if table == "regression" else "success rate")
        ax.legend(fontsize=7, loc="upper right")
        fig.tight_layout()
        save_figure(fig, d / "table.png")
    except ImportError:  # pragma: no cover
        pass
    return result


def _success_bars(ax, table: str, rows: list[dict]) -> None:
    """One table's success per variant (mean, 95 % interval) beside the paper's, on ``ax``."""
    key = "target_success_rate" if table == "regression" else "success_rate"
    x = np.arange(len(rows))
    mean = [r[key]["mean"] if math.isfinite(r[key]["mean"]) else 0.0 for r in rows]
    ci = [r[key]["ci95"] if math.isfinite(r[key]["ci95"]) else 0.0 for r in rows]
    ax.bar(x - 0.2, mean, 0.4, yerr=ci, capsize=3, label="lapclip (95 % CI)")
    paper = [PAPER_SUCCESS.get(table, {}).get(r["variant"]) for r in rows]
    ax.bar(x + 0.2, [np.nan if v is None else v for v in paper], 0.4, color="0.7", label="paper")
    ax.set_xticks(x, [r["variant"] for r in rows], rotation=35, ha="right", fontsize=7)
    ax.set_ylim(0, 1)
    ax.set_title(f"{table} ({rows[0]['seeds'] if rows else 0} seeds)", fontsize=9)


def summary_figure(out: Path, path: Path) -> list[str]:
    """One panel per table.json under ``out``: our success (mean, 95 % interval) and the paper's. Returns the
    tables drawn."""
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    tables = [t for t in TABLES if (out / t / "table.json").is_file()]
    if not tables:
        raise AblateError(f"no table.json under {out}: run lapclip ablate TABLE first")
    fig, axes = plt.subplots(1, len(tables), figsize=(3.2 * len(tables), 3.4), squeeze=False)
    for ax, table in zip(axes[0], tables):
        _success_bars(ax, table, json.loads((out / table / "table.json").read_text())["rows"])
    axes[0][0].set_ylabel("success (regression: targets within 1 mm)", fontsize=8)
    axes[0][0].legend(fontsize=7, loc="upper right")
    fig.tight_layout()
    save_figure(fig, path)
    return tables
