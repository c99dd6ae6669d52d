"""The seed paper's regression baseline: a network that regresses the six clip targets directly.

Ablation "regression": instead of segmenting the target regions and fitting splines, the
network outputs the three clip targets of each vessel (6 points, camera frame C) and is trained with
the symmetric chamfer loss between its three points and the true three of each vessel (the order of
the three does not matter). The paper reports that this fails: 1 % of the targets within 1 mm.

Network (``TargetRegressor``): the segmentation backbone (PointTransformerNet, warm-started from the
pre-trained weights, its head replaced) gives per point, for each of the 6 targets, a vote weight and
an offset; a target is the softmax-weighted mean over points of (point + offset). Trained on the same 60
three-label clouds and with the same trainable part (head + 3 up stages) as the fine-tuning workflow;
no augmentation (an augmentation would have to move the targets with the cloud).

True targets of a cloud (``true_targets_C``): the localizer run on the ground-truth target regions
(the same splines and target rule the segmentation pipeline ends in), so both methods are scored
against the same six points: per true target the distance to the nearest predicted target of its
vessel; success when below 1 mm (the paper's regression threshold).
"""

from __future__ import annotations

import time
from pathlib import Path

import numpy as np
import torch
from torch import nn

from lapclip.systems.types import VESSEL_TARGET_LABEL, VESSELS, to_three_labels

N_TARGETS = 3                 # per vessel
SUCCESS_M = 1e-3              # the paper's threshold for the regression baseline


def true_targets_C(sample: dict, config=None) -> np.ndarray:
    """(2, 3, 3) the three clip targets of each vessel (duct, artery) in C, m; NaN where not found."""
    from pydrake.math import RigidTransform

    X_WC = RigidTransform(np.asarray(sample["X_WC"], float).reshape(4, 4))
    pts = np.asarray(sample["points"], float)
    lab = to_three_labels(np.asarray(sample["labels"]))
    return targets_C_from_labels(pts, lab, X_WC, config)


def targets_C_from_labels(points_C, labels3, X_WC, config=None) -> np.ndarray:
    """(2, 3, 3) clip targets in C from a 3-label segmentation (the segmentation pipeline's output)."""
    from lapclip.systems.localizer.localize import localize_vessel

    X_CW = X_WC.inverse()
    out = np.full((2, N_TARGETS, 3), np.nan)
    for v, vessel in enumerate(VESSELS):
        loc = localize_vessel(points_C[labels3 == VESSEL_TARGET_LABEL[vessel]], X_WC, vessel, config)
        for k, t in enumerate(loc.targets[:N_TARGETS]):
            if t.found and np.all(np.isfinite(t.p_W)):
                out[v, k] = X_CW.multiply(np.asarray(t.p_W, float))
    return out


def target_errors(pred: np.ndarray, true: np.ndarray) -> np.ndarray:
    """(2, 3) per true target the distance (m) to the nearest predicted target of the same vessel (NaN
    where the true target is unknown, inf where the vessel has no prediction)."""
    err = np.full((2, N_TARGETS), np.nan)
    for v in range(2):
        p = pred[v][np.all(np.isfinite(pred[v]), axis=1)]
        for k in range(N_TARGETS):
            if np.all(np.isfinite(true[v, k])):
                err[v, k] = np.inf if len(p) == 0 else float(np.min(np.linalg.norm(p - true[v, k], axis=1)))
    return err


class TargetRegressor(nn.Module):
    """Per point, for each of 6 targets, a vote logit and an offset (module docstring)."""

    def __init__(self, backbone: nn.Module, offset_scale_m: float = 0.05):
        super().__init__()
        self.backbone = backbone
        self.offset_scale_m = offset_scale_m
        self.arch = getattr(backbone, "arch", "ptnet")

    def forward(self, pos: torch.Tensor) -> torch.Tensor:
        """pos (B, N, 3) m -> (B, 2, 3, 3) targets, m, in pos's frame."""
        out = self.backbone(pos)                                    # (B, N, 24)
        B, N, _ = out.shape
        out = out.view(B, N, 2 * N_TARGETS, 4)
        w = torch.softmax(out[..., 0], dim=1)                       # over points
        votes = pos[:, :, None, :] + self.offset_scale_m * out[..., 1:]
        return (w[..., None] * votes).sum(1).view(B, 2, N_TARGETS, 3)


def make_regressor(init: str | Path | None, seed: int = 0) -> TargetRegressor:
    """The backbone of ``init`` (a segmentation checkpoint; None: random) with a new 24-output head."""
    from lapclip.systems.segmenter.checkpoint import read_checkpoint
    from lapclip.systems.segmenter.networks import make_network

    torch.manual_seed(seed)
    backbone = make_network("ptnet", 2 * N_TARGETS * 4)
    if init is not None:
        ck = read_checkpoint(init)
        own = backbone.state_dict()
        body = {k: v.float() for k, v in ck["state_dict"].items()
                if not k.startswith("mlp_output") and k in own and own[k].shape == v.shape}
        backbone.load_state_dict(body, strict=False)
    return TargetRegressor(backbone)


def symmetric_chamfer(pred: torch.Tensor, true: torch.Tensor, mask: torch.Tensor) -> torch.Tensor:
    """Mean over (cloud, vessel) of the symmetric chamfer between 3 predicted and 3 true points, mm.
    pred/true (B, 2, 3, 3) m; mask (B, 2) which vessels have true targets."""
    d = torch.cdist(pred * 1e3, torch.nan_to_num(true) * 1e3)     # (B, 2, 3, 3) mm
    ch = d.min(-1).values.mean(-1) + d.min(-2).values.mean(-1)    # (B, 2)
    return (ch * mask).sum() / mask.sum().clamp(min=1)


def _crop(points: np.ndarray, n: int, rng: np.random.Generator) -> np.ndarray:
    if len(points) > n:
        c = points.mean(0)
        keep = np.argpartition(((points - c) ** 2).sum(1), n - 1)[:n]
        points = points[np.sort(keep)]
    pick = rng.choice(len(points), n, replace=len(points) < n)
    return points[pick]


def train_regressor(data_dir, out_dir, *, init=None, epochs: int = 10, points: int = 5000, batch: int = 8,
                    lr: float = 2.5e-4, seed: int = 0, up_stages: int = 3, threads: int = 2,
                    max_steps: int = 0, hold_out: float = 0.1) -> dict:
    """Trains a TargetRegressor on a folder of samples; writes out_dir/regressor.pt and returns
    {"log": [per-epoch rows], "wall_s"}. The split and seeds follow train.py's conventions."""
    from lapclip.systems.pointcloud.samples import load_sample, sample_paths
    from lapclip.systems.segmenter.training.trainer import set_trainable, split_indices

    torch.set_num_threads(threads)
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    paths = sample_paths(data_dir)
    if not paths:
        raise ValueError(f"{data_dir}: no samples")
    tr, va = split_indices(len(paths), hold_out, seed)
    samples = [load_sample(p) for p in paths]
    pts = [np.asarray(s["points"], np.float32) for s in samples]
    tgt = [true_targets_C(s) for s in samples]
    model = make_regressor(init, seed)
    set_trainable(model.backbone, "finetune", up_stages)
    for p in model.backbone.mlp_output.parameters():
        p.requires_grad_(True)
    opt = torch.optim.Adam([p for p in model.parameters() if p.requires_grad], lr=lr)
    rows, t0 = [], time.perf_counter()
    for epoch in range(epochs):
        model.train()
        rng = np.random.default_rng([seed, epoch])
        order = rng.permutation(tr)
        losses = []
        for step, b0 in enumerate(range(0, len(order), batch)):
            if max_steps and step >= max_steps:
                break
            idx = order[b0:b0 + batch]
            x = torch.from_numpy(np.stack([_crop(pts[i], points, rng) for i in idx]))
            y = torch.from_numpy(np.stack([tgt[i] for i in idx])).float()
            mask = torch.isfinite(y).all(-1).all(-1).float()
            loss = symmetric_chamfer(model(x), y, mask)
            opt.zero_grad()
            loss.backward()
            opt.step()
            losses.append(float(loss.detach()))
        val = evaluate_regressor(model, [samples[i] for i in va], targets=[tgt[i] for i in va])
        rows.append({"epoch": epoch, "train_chamfer_mm": float(np.mean(losses)) if losses else float("nan"),
                     "val_target_error_mm": val["target_error_mm"], "wall_s": time.perf_counter() - t0})
    torch.save({"state_dict": model.state_dict(), "init": None if init is None else str(init), "seed": seed,
                "epochs": epochs}, out / "regressor.pt")
    return {"log": rows, "wall_s": time.perf_counter() - t0, "model": model}


@torch.no_grad()
def predict(model: TargetRegressor, points_C: np.ndarray) -> np.ndarray:
    model.eval()
    return model(torch.from_numpy(np.asarray(points_C, np.float32))[None]).numpy()[0].astype(np.float64)


def evaluate_regressor(model: TargetRegressor, samples, targets=None) -> dict:
    """Target errors of the regressor on samples (whole clouds): success = below 1 mm."""
    errs = []
    for k, s in enumerate(samples):
        true = true_targets_C(s) if targets is None else targets[k]
        errs.append(target_errors(predict(model, s["points"]), true))
    return summarize_target_errors(errs)


def summarize_target_errors(errs) -> dict:
    e = np.concatenate([np.ravel(x) for x in errs]) if errs else np.zeros(0)
    e = e[~np.isnan(e)]
    fin = e[np.isfinite(e)]
    return {"n_targets": int(len(e)),
            "target_success_rate": float(np.mean(e < SUCCESS_M)) if len(e) else None,
            "target_error_mm": float(np.median(fin) * 1e3) if len(fin) else None}
