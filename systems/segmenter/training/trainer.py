"""Pre-training and fine-tuning of the segmentation networks (``lapclip train``).

- pretrain: 7 classes, class-weighted cross entropy (weights from the training split's counts only).
- finetune: starts from ``init`` (a 7-class checkpoint), trains on 3-label data (to_three_labels) with the
  merged loss (LogitMerging default, ProbabilityMerging option); by default only the head and the three
  up-sampling stages train, and the frozen modules stay in eval mode (their statistics do not change).

Adam, lr_e = lr * 0.98**e (5e-4 pretrain, 2.5e-4 fine-tune), seeded hold-out split, seeded shuffling and
augmentation (per sample and epoch), padded fixed-N batches (each cloud resampled to ``points``).
Every epoch writes ``OUT/last.pt`` (resume state), ``OUT/model.pt`` (compact checkpoint: fp16 parameters),
``OUT/log.json``, ``OUT/log.csv`` and ``OUT/loss.png``. ``resume=True`` continues from ``OUT/last.pt``.

Data parallel: run under ``torchrun --nproc-per-node K -m lapclip.diagrams.cli train ...``; each process
takes its DistributedSampler share, gradients are all-reduced (gloo on CPU, nccl on CUDA); rank 0 logs,
validates and writes files. ``batch`` is per process.
"""

from __future__ import annotations

import csv
import dataclasses
import json
import logging
import os
import sys
import time
from pathlib import Path

import numpy as np
import torch

from lapclip.systems.segmenter import merging
from lapclip.systems.segmenter.checkpoint import CheckpointError, load_checkpoint, save_checkpoint
from lapclip.systems.segmenter.config import DECODINGS, TrainConfig, finetune_augment, pretrain_augment
from lapclip.systems.segmenter.metrics import cloud_miou
from lapclip.systems.segmenter.networks import finetune_modules, make_network
from lapclip.systems.segmenter.training import losses
from lapclip.systems.segmenter.training.augment import augment
from lapclip.systems.types import NUM_CLASSES, to_three_labels

log = logging.getLogger(__name__)


# How the Segmenter decodes a network by default, by the stage that made it (TrainConfig.decode overrides).
# A pre-training on 7-label clouds learns where a target region lies on the vessel: "region" decodes the
# window where that evidence is (our held-out phantoms, decode.py). A fine-tuning learns the target regions
# from 60 three-label clouds with the paper's inverse-frequency class weights: "debiased" takes the argmax of
# its merged probabilities divided by those weights ** 0.5 (decode.debiased_labels), and "completed" grows
# those regions to the defined 60 mm where they stop short (decode.completed_labels). Chosen on the rodlet
# validation set (36 clouds, seed 51) over four fine-tuned networks, never on a test set (success / target
# mIoU): debiased 95.8-98.6 % / 0.711-0.773, argmax 94.4-98.6 % / 0.645-0.703, middle 86.1-98.6 %,
# region 86.1-91.7 % (README, "Adapt to your phantom"); then with a second split (seed 52; 216 targets in
# all): completed 94.4-98.6 % against debiased 88.9-98.6 %, never fewer targets.
DEFAULT_DECODE = {"pretrain": "region", "finetune": "completed"}
# Test-time views recorded by stage (TrainConfig.tta overrides). A fine-tuned network's probabilities averaged
# over the cloud and 7 fixed rotations of it (augment.test_time_copies) place the completed regions better:
# chosen on three rodlet validation splits (seeds 51, 52, 53: 396 clouds of 66 phantoms, 792 targets), README
# fine-tuning seeds 0 / 1, one view -> 8 views: success 96.6 -> 98.7 % / 96.0 -> 98.0 %, target mIoU +0.05-0.07.
DEFAULT_TTA = {"pretrain": 1, "finetune": 8}


class TrainError(ValueError):
    """A user mistake in the training set-up (one line)."""


def resample(n_have: int, n_want: int, rng: np.random.Generator) -> np.ndarray:
    """Indices picking n_want of n_have points: without replacement when possible, else all + repeats."""
    if n_have >= n_want:
        return np.sort(rng.choice(n_have, n_want, replace=False))
    extra = rng.choice(n_have, n_want - n_have, replace=True)
    return np.concatenate([np.arange(n_have), extra])


def split_indices(n: int, hold_out: float, seed: int) -> tuple[np.ndarray, np.ndarray]:
    """Seeded random split into (train, validation) index arrays; at least one of each when n >= 2."""
    perm = np.random.default_rng([seed, 7919]).permutation(n)
    n_val = int(round(n * hold_out))
    if hold_out > 0 and n >= 2:
        n_val = min(max(n_val, 1), n - 1)
    return np.sort(perm[n_val:]), np.sort(perm[:n_val])


class CloudDataset(torch.utils.data.Dataset):
    """Samples of a folder as (points (N, 3) float32, labels (N,) int64) tensors for training.

    Args:
        paths: sample files.
        num_labels: 7 (pretrain: the 7 classes) or 3 (finetune: to_three_labels).
        points: points per cloud after resampling.
        augment_cfg: AugmentConfig, or None for no augmentation (validation).
        seed: base seed; the rng of item i in epoch e is default_rng([seed, e, i]).
        crop: a cloud with more than ``points`` points is cropped to the ``points`` nearest to its own
            centroid (jittered +-2 cm when augmenting) instead of thinned, so training sees the point
            density of inference. The crop never looks at the labels: an earlier version centred it on
            the ground-truth target midpoint, so the network learned positions relative to the targets
            that it cannot have at inference (whole clouds, centred on their mean). Choose ``points``
            above the largest cloud (phantom clouds: < 7,000) to train on whole clouds.
    """

    def __init__(self, paths, num_labels: int, points: int, augment_cfg=None, seed: int = 0, crop: bool = True):
        self.paths = list(paths)
        self.crop = crop
        self.num_labels, self.points, self.augment_cfg, self.seed = num_labels, points, augment_cfg, seed
        self.epoch = 0
        self._cache: dict = {}

    def set_epoch(self, epoch: int) -> None:
        self.epoch = epoch

    def raw(self, i: int):
        if i not in self._cache:
            from lapclip.systems.pointcloud.samples import load_sample

            d = load_sample(self.paths[i])
            lab = d["labels"].astype(np.int64)
            if self.num_labels == 3:
                lab = to_three_labels(lab)
            centre = d["points"].astype(np.float64).mean(0)  # never the labels (see the class docs)
            self._cache[i] = (d["points"].astype(np.float32), lab, centre)
        return self._cache[i]

    def __len__(self):
        return len(self.paths)

    def __getitem__(self, i):
        pts, lab, centre = self.raw(i)
        if self.augment_cfg is not None:
            rng = np.random.default_rng([self.seed, self.epoch, i])
        else:
            rng = np.random.default_rng([self.seed, 104729, i])
        if self.crop and len(pts) > self.points:
            # Keep the full density: the `points` nearest to the centroid (+- 2 cm when augmenting).
            c = centre + (rng.uniform(-0.02, 0.02, 3) if self.augment_cfg is not None else 0.0)
            keep = np.sort(np.argpartition(((pts - c) ** 2).sum(1), self.points - 1)[: self.points])
            pts, lab = pts[keep], lab[keep]
        if self.augment_cfg is not None:
            pts, lab = augment(pts, lab, rng, self.augment_cfg)
        pick = resample(len(pts), self.points, rng)
        return torch.from_numpy(np.ascontiguousarray(pts[pick], np.float32)), torch.from_numpy(lab[pick])


def training_class_counts(ds: CloudDataset, num_labels: int) -> np.ndarray:
    counts = np.zeros(num_labels, np.int64)
    for i in range(len(ds)):
        counts += np.bincount(ds.raw(i)[1], minlength=num_labels)[:num_labels]  # before cropping
    return counts


def _dist_info():
    world = int(os.environ.get("WORLD_SIZE", "1"))
    rank = int(os.environ.get("RANK", "0"))
    local = int(os.environ.get("LOCAL_RANK", "0"))
    return world, rank, local


def set_trainable(model: torch.nn.Module, stage: str, up_stages: int) -> list[torch.nn.Module]:
    """Freeze for fine-tuning; returns the trainable modules (all of the model when nothing is frozen)."""
    if stage != "finetune" or up_stages < 0:
        model.requires_grad_(True)
        return [model]
    model.requires_grad_(False)
    mods = finetune_modules(model, up_stages)
    for m in mods:
        m.requires_grad_(True)
    return mods


def set_train_mode(model: torch.nn.Module, trainable: list[torch.nn.Module]) -> None:
    """Train mode for the trainable modules only; frozen modules stay in eval mode (BN stats fixed)."""
    model.eval()
    for m in trainable:
        m.train()


def _plot(log_rows: list[dict], path: Path) -> None:
    try:
        import matplotlib

        matplotlib.use("Agg")
        import matplotlib.pyplot as plt
    except ImportError:  # pragma: no cover
        return
    fig, ax = plt.subplots(1, 2, figsize=(9, 3.5))
    e = [r["epoch"] for r in log_rows]
    ax[0].plot(e, [r["train_loss"] for r in log_rows], label="train")
    if any(r.get("val_loss") is not None for r in log_rows):
        ax[0].plot(e, [r.get("val_loss") for r in log_rows], label="validation")
    ax[0].set_xlabel("epoch"); ax[0].set_ylabel("loss"); ax[0].legend()
    for key in ("val_miou", "val_target_miou"):
        ax[1].plot(e, [r.get(key) for r in log_rows], label=key)
    ax[1].set_xlabel("epoch"); ax[1].set_ylim(0, 1); ax[1].legend()
    fig.tight_layout()
    fig.savefig(path, dpi=90)
    plt.close(fig)


def _write_logs(out: Path, rows: list[dict]) -> None:
    (out / "log.json").write_text(json.dumps(rows, indent=2) + "\n")
    keys = list(rows[0]) if rows else []
    with open(out / "log.csv", "w", newline="") as f:
        w = csv.DictWriter(f, fieldnames=keys)
        w.writeheader()
        w.writerows(rows)
    _plot(rows, out / "loss.png")


def validate(model, ds: CloudDataset, stage: str, merge_mode: str, weights, device, batch: int) -> dict:
    """Loss, per-cloud mIoU and target mIoU on a dataset (eval mode, no augmentation)."""
    if len(ds) == 0:
        return {"val_loss": None, "val_miou": None, "val_target_miou": None}
    was = [m.training for m in model.modules()]
    model.eval()
    tot, n = 0.0, 0
    mi, tmi = [], []
    with torch.inference_mode():
        for s in range(0, len(ds), batch):
            items = [ds[i] for i in range(s, min(len(ds), s + batch))]
            x = torch.stack([a for a, _ in items]).to(device)
            y = torch.stack([b for _, b in items]).to(device)
            logits = model(x)
            if stage == "finetune":
                loss = losses.finetune_loss(logits, y, weights, merge_mode)
                pred = merging.merged_scores(logits, merge_mode if logits.shape[-1] == 7 else "none")[1]
                ncls = 3
            else:
                loss = losses.weighted_ce(logits, y, weights)
                pred = logits.argmax(-1)
                ncls = logits.shape[-1]
            tot += float(loss) * len(items)
            n += len(items)
            for p, r in zip(pred.cpu().numpy(), y.cpu().numpy()):
                a, b = cloud_miou(p, r, ncls)
                mi.append(a); tmi.append(b)
    for m, w in zip(model.modules(), was):
        m.training = w
    return {"val_loss": tot / n, "val_miou": _mean_or_nan(mi), "val_target_miou": _mean_or_nan(tmi)}


def _mean_or_nan(values) -> float:
    """The mean of the finite values; NaN (without numpy's empty-slice warning) when there is none, e.g. a
    validation split whose clouds hold no target region."""
    v = np.asarray(values, float)
    v = v[np.isfinite(v)]
    return float(v.mean()) if len(v) else float("nan")


# What a training writes into its folder (the module docstring); any of them there means a run is.
TRAIN_OUTPUTS = ("last.pt", "model.pt", "log.json", "log.csv", "loss.png", ".last.pt.tmp")


def check_out_dir(out: Path, resume: bool) -> None:
    """Before any work: a folder that holds a training run is continued (``resume``) or refused, never
    restarted over; the folder must be writable (or creatable). Writes nothing."""
    import os

    if out.exists() and not out.is_dir():
        raise TrainError(f"--out {out} is a file, not a folder")
    found = [n for n in TRAIN_OUTPUTS if (out / n).exists()]
    if found and not resume:
        raise TrainError(f"--out {out} holds a training run ({', '.join(found)}): add --resume to continue it, "
                         "or choose another folder")
    parent = out
    while not parent.exists():
        parent = parent.parent
    if not os.access(parent, os.W_OK | os.X_OK):
        raise TrainError(f"cannot write to --out {out}: {parent} is not writable")


def train(cfg: TrainConfig, data_dir, out_dir, *, init=None, resume: bool = False, progress: bool = True,
          device: str = "auto") -> dict:
    """Run one training (see the module docstring). Returns a summary dict (rank 0's view)."""
    from lapclip.systems.pointcloud.samples import sample_paths

    if cfg.stage not in ("pretrain", "finetune"):
        raise TrainError(f"stage must be 'pretrain' or 'finetune', got {cfg.stage!r}")
    if cfg.merge_mode not in ("logit", "probability"):
        raise TrainError(f"merge mode must be 'logit' or 'probability', got {cfg.merge_mode!r}")
    if cfg.points < 64:
        raise TrainError(f"--points {cfg.points} < 64 (the networks need at least 64 points)")
    if cfg.stage == "finetune" and not init and not resume:
        log.warning("fine-tuning without --init: training a fresh 7-output network on 3 labels")
    if cfg.decode not in ("",) + DECODINGS:
        raise TrainError(f"decode must be one of {', '.join(DECODINGS)}, got {cfg.decode!r}")
    decode = cfg.decode or DEFAULT_DECODE[cfg.stage]
    if cfg.tta < 0:
        raise TrainError(f"tta (test-time views) must be >= 1, or 0 for the stage's default; got {cfg.tta}")
    tta = cfg.tta or DEFAULT_TTA[cfg.stage]
    if not 0 <= cfg.hold_out < 1:
        raise TrainError(f"--hold-out must be a fraction in [0, 1), got {cfg.hold_out}")
    out = Path(out_dir)
    check_out_dir(out, resume)
    paths = []
    for part in str(data_dir).split("+"):  # several folders: DIR1+DIR2
        found = sample_paths(part) if Path(part).is_dir() else []
        if not found:
            raise TrainError(f"{part}: no sample_*.npz files (make some with `lapclip generate`)")
        paths += found

    world, rank, local = _dist_info()
    if device == "auto":
        device = "cuda" if torch.cuda.is_available() else "cpu"
    if device == "cuda":
        torch.cuda.set_device(local)
        dev = torch.device("cuda", local)
    else:
        dev = torch.device("cpu")
    if world > 1 and not torch.distributed.is_initialized():
        torch.distributed.init_process_group(backend="nccl" if device == "cuda" else "gloo")
    if cfg.threads > 0:
        torch.set_num_threads(cfg.threads)
    torch.manual_seed(cfg.seed)
    is_main = rank == 0
    if is_main:
        out.mkdir(parents=True, exist_ok=True)

    if cfg.num_classes not in (3, NUM_CLASSES):
        raise TrainError(f"num_classes must be 3 or {NUM_CLASSES}, got {cfg.num_classes}")
    num_labels = cfg.num_classes if cfg.stage == "pretrain" else 3
    aug = cfg.augment or (pretrain_augment() if cfg.stage == "pretrain" else finetune_augment())
    tr_idx, va_idx = split_indices(len(paths), cfg.hold_out, cfg.seed)
    train_ds = CloudDataset([paths[i] for i in tr_idx], num_labels, cfg.points, aug, cfg.seed)
    val_ds = CloudDataset([paths[i] for i in va_idx], num_labels, cfg.points, None, cfg.seed)
    counts = training_class_counts(train_ds, num_labels)
    weights = losses.class_weights(counts, cfg.class_weight_power).to(dev)

    # Model.
    if init:
        try:
            model, ck = load_checkpoint(init, arch=cfg.arch or None, num_classes=cfg.num_classes)
        except CheckpointError as e:
            raise TrainError(str(e)) from None
    else:
        model = make_network(cfg.arch, cfg.num_classes)
    model.to(dev)
    teacher = None
    if cfg.stage == "finetune" and cfg.keep_classes > 0 and init:
        teacher, _ = load_checkpoint(init, arch=cfg.arch or None, num_classes=NUM_CLASSES)
        teacher.to(dev).eval().requires_grad_(False)
    trainable = set_trainable(model, cfg.stage, cfg.finetune_up_stages)
    params = [p for p in model.parameters() if p.requires_grad]
    lr = cfg.lr or (5e-4 if cfg.stage == "pretrain" else 2.5e-4)
    opt = torch.optim.Adam(params, lr=lr)
    sched = torch.optim.lr_scheduler.LambdaLR(opt, lambda e: cfg.lr_decay ** e)
    rows: list[dict] = []
    start_epoch = 0
    wall0 = 0.0
    if resume and (out / "last.pt").is_file():
        st = torch.load(out / "last.pt", map_location=dev, weights_only=False)
        if st.get("arch") != model.arch:
            raise TrainError(f"{out / 'last.pt'}: holds a {st.get('arch')!r} run, not {model.arch!r}")
        model.load_state_dict(st["model"])
        opt.load_state_dict(st["optimizer"])
        sched.load_state_dict(st["scheduler"])
        start_epoch, rows, wall0 = st["epoch"] + 1, st["log"], st.get("wall_s", 0.0)
        if is_main:
            log.info("resuming at epoch %d", start_epoch)
    elif resume and is_main:
        log.info("nothing to resume in %s: starting fresh", out)

    ddp = model
    if world > 1:
        ddp = torch.nn.parallel.DistributedDataParallel(model, device_ids=[local] if device == "cuda" else None)
    sampler = (torch.utils.data.distributed.DistributedSampler(train_ds, world, rank, shuffle=True, seed=cfg.seed)
               if world > 1 else None)
    gen = torch.Generator().manual_seed(cfg.seed)
    loader = torch.utils.data.DataLoader(train_ds, batch_size=cfg.batch, shuffle=sampler is None, sampler=sampler,
                                         num_workers=cfg.workers, drop_last=len(train_ds) > cfg.batch * world,
                                         generator=gen, persistent_workers=False)
    t_start = time.perf_counter()
    step_times = []
    info = {"arch": model.arch, "stage": cfg.stage, "world_size": world, "device": str(dev),
            "n_train": len(train_ds), "n_val": len(val_ds), "class_counts": counts.tolist(),
            "data": "+".join(Path(p).name for p in str(data_dir).split("+")),
            "init": None if not init else Path(init).name}
    for epoch in range(start_epoch, cfg.epochs):
        train_ds.set_epoch(epoch)
        gen.manual_seed(cfg.seed * 1000 + epoch)
        if sampler is not None:
            sampler.set_epoch(epoch)
        set_train_mode(model, trainable)
        it = loader
        bar = None
        if progress and is_main:
            from tqdm import tqdm

            bar = it = tqdm(loader, desc=f"{cfg.stage} {epoch + 1}/{cfg.epochs}", unit="batch", leave=False)
        tot, n, correct, seen = 0.0, 0, 0, 0
        for step, (x, y) in enumerate(it):
            if cfg.max_steps_per_epoch and step >= cfg.max_steps_per_epoch:
                break
            t0 = time.perf_counter()
            x, y = x.to(dev), y.to(dev)
            logits = ddp(x)
            if cfg.stage == "finetune":
                loss = losses.finetune_loss(logits, y, weights, cfg.merge_mode)
                if teacher is not None and logits.shape[-1] == NUM_CLASSES:
                    with torch.no_grad():
                        t7 = losses.align_teacher_identity(torch.softmax(teacher(x), -1), y)
                    loss = loss + cfg.keep_classes * losses.keep_classes_loss(logits, t7)
                pred = merging.merge_logits(logits, cfg.merge_mode).argmax(-1) if logits.shape[-1] == 7 \
                    else logits.argmax(-1)
            else:
                loss = losses.weighted_ce(logits, y, weights)
                pred = logits.argmax(-1)
            opt.zero_grad(set_to_none=True)
            loss.backward()
            opt.step()
            step_times.append(time.perf_counter() - t0)
            tot += float(loss.detach()) * len(x)
            n += len(x)
            correct += int((pred == y).sum())
            seen += y.numel()
            if bar is not None:
                bar.set_postfix(loss=f"{tot / n:.4f}", acc=f"{correct / max(seen, 1):.3f}")
        sched.step()
        if world > 1:
            t = torch.tensor([tot, float(n), float(correct), float(seen)], device=dev, dtype=torch.float64)
            torch.distributed.all_reduce(t)
            tot, n, correct, seen = float(t[0]), int(t[1]), int(t[2]), int(t[3])
        if is_main:
            row = {"epoch": epoch, "lr": opt.param_groups[0]["lr"] / cfg.lr_decay,
                   "train_loss": tot / max(n, 1), "train_acc": correct / max(seen, 1),
                   "wall_s": wall0 + time.perf_counter() - t_start}
            row.update(validate(model, val_ds, cfg.stage, cfg.merge_mode, weights, dev, cfg.batch))
            rows.append(row)
            # One line per epoch on stderr, with or without the progress bar (which closes each epoch).
            fields = ", ".join(f"{k} {v:.4g}" if isinstance(v, float) else f"{k} {v}"
                               for k, v in row.items() if k != "epoch")
            summary_line = f"epoch {epoch + 1}/{cfg.epochs}: {fields}"
            print(summary_line, file=sys.stderr, flush=True)
            tinfo = dict(info, epochs_done=epoch + 1, wall_s=row["wall_s"], last=row, config=dataclasses.asdict(cfg))
            save_checkpoint(out / "model.pt", model, num_classes=cfg.num_classes,
                            config={"train": dataclasses.asdict(cfg)},
                            class_weights=weights.cpu().tolist(),
                            merge_mode=cfg.merge_mode if cfg.stage == "finetune" else "probability",
                            train_info=tinfo, decode=decode, tta=tta)
            state = {"arch": model.arch, "model": model.state_dict(), "optimizer": opt.state_dict(),
                     "scheduler": sched.state_dict(), "epoch": epoch, "log": rows, "wall_s": row["wall_s"]}
            torch.save(state, out / ".last.pt.tmp")
            (out / ".last.pt.tmp").replace(out / "last.pt")
            _write_logs(out, rows)
    if world > 1:
        # Each rank records a checksum of its weights: equal across ranks when gradients were all-reduced.
        chk = float(sum(p.detach().double().sum() for p in model.parameters()))
        (Path(out_dir) / f"ddp_rank{rank}.json").write_text(json.dumps({"rank": rank, "checksum": chk}))
        torch.distributed.barrier()
        torch.distributed.destroy_process_group()
    summary = {"out": str(out), "epochs": cfg.epochs, "log": rows[-1] if rows else None,
               "step_ms_median": 1e3 * float(np.median(step_times)) if step_times else None,
               "world_size": world}
    return summary
