"""Segmenter checkpoints: save, load, and check what they hold.

A checkpoint is a ``torch.save`` dict:
``{"format": "lapclip-segmenter/1", "arch": str, "num_classes": int, "config": dict (network kwargs and
the TrainConfig as a dict), "state_dict": {name: tensor} (fp16 parameters when compact), "class_weights":
list[float] | None, "merge_mode": str ("logit" | "probability" | "none"), "decode": str (how the Segmenter
decodes this network's target regions unless told otherwise: "region" | "middle" | "argmax"; absent in
older files = "region"), "tta": int (test-time views the Segmenter averages unless told otherwise;
absent = 1), "train_info": dict}``.
Training resume state (optimizer, epoch, log) lives in a separate ``last.pt`` written by train.py.
"""

from __future__ import annotations

from pathlib import Path

import torch

from lapclip.systems.segmenter.networks import NETWORKS, make_network

FORMAT = "lapclip-segmenter/1"


class CheckpointError(ValueError):
    """A checkpoint that is missing, unreadable, or does not match what the caller needs (one line)."""


def state_dict_fp16(model: torch.nn.Module) -> dict:
    """The state dict with floating-point parameters in fp16; buffers (BatchNorm running statistics, whose
    variances can lie below fp16's smallest normal number) stay as they are."""
    params = {name for name, _ in model.named_parameters()}
    return {k: (v.detach().cpu().half() if v.is_floating_point() and k in params else v.detach().cpu())
            for k, v in model.state_dict().items()}


def save_checkpoint(path, model: torch.nn.Module, *, num_classes: int, config: dict | None = None,
                    class_weights=None, merge_mode: str = "logit", train_info: dict | None = None,
                    compact: bool = True, decode: str = "region", tta: int = 1) -> Path:
    """Write a checkpoint atomically (temporary file + rename). Returns the path."""
    path = Path(path)
    if int(tta) < 1:
        raise ValueError(f"save_checkpoint: tta (test-time views) must be >= 1, got {tta}")
    path.parent.mkdir(parents=True, exist_ok=True)
    sd = state_dict_fp16(model) if compact else {k: v.detach().cpu() for k, v in model.state_dict().items()}
    ckpt = {"format": FORMAT, "arch": model.arch, "num_classes": int(num_classes), "config": dict(config or {}),
            "state_dict": sd,
            "class_weights": None if class_weights is None else [float(w) for w in class_weights],
            "merge_mode": merge_mode, "decode": decode, "tta": int(tta), "train_info": dict(train_info or {})}
    tmp = path.with_name(f".{path.name}.tmp")
    torch.save(ckpt, tmp)
    tmp.replace(path)
    return path


def read_checkpoint(path) -> dict:
    path = Path(path)
    if not path.is_file():
        raise CheckpointError(f"{path}: checkpoint file does not exist")
    try:
        ckpt = torch.load(path, map_location="cpu", weights_only=True)
    except Exception as e:  # noqa: BLE001 - any unpickling failure is a bad file for the user
        raise CheckpointError(f"{path}: not a readable checkpoint ({type(e).__name__})") from None
    if not isinstance(ckpt, dict) or ckpt.get("format") != FORMAT:
        raise CheckpointError(f"{path}: not a lapclip segmenter checkpoint (format {FORMAT!r} expected)")
    return ckpt


def load_checkpoint(path, *, arch: str | None = None, num_classes: int | None = None,
                    device: str = "cpu") -> tuple[torch.nn.Module, dict]:
    """Build the network a checkpoint describes and load its weights (fp32, eval mode).

    Args:
        path: checkpoint file.
        arch: required architecture, or None/"" to accept any.
        num_classes: required class count, or None to accept any.
    Raises:
        CheckpointError on a missing/unreadable file or an architecture/class-count mismatch.
    """
    ckpt = read_checkpoint(path)
    if ckpt["arch"] not in NETWORKS:
        raise CheckpointError(f"{path}: unknown architecture {ckpt['arch']!r}")
    if arch and ckpt["arch"] != arch:
        raise CheckpointError(f"{path}: checkpoint holds a {ckpt['arch']!r} network, {arch!r} was asked for")
    if num_classes is not None and ckpt["num_classes"] != num_classes:
        raise CheckpointError(f"{path}: checkpoint has {ckpt['num_classes']} classes, {num_classes} expected")
    model = make_network(ckpt["arch"], ckpt["num_classes"])
    sd = {k: (v.float() if v.is_floating_point() else v) for k, v in ckpt["state_dict"].items()}
    try:
        model.load_state_dict(sd)
    except RuntimeError as e:
        first = str(e).strip().splitlines()[0]
        raise CheckpointError(f"{path}: weights do not fit the {ckpt['arch']!r} network ({first})") from None
    model.to(device).eval()
    return model, ckpt


def with_new_head(path, num_classes: int, out, *, seed: int = 0) -> Path:
    """Write a copy of a checkpoint whose head (``mlp_output``) is freshly initialized for
    ``num_classes`` outputs and whose body keeps the trained weights: a warm start for a pre-training
    with another class count (e.g. the 3-class "no additional classes" ablation).

    Raises:
        CheckpointError when the file is unreadable.
    """
    ckpt = read_checkpoint(path)
    torch.manual_seed(seed)
    model = make_network(ckpt["arch"], int(num_classes))
    own = model.state_dict()
    body = {k: v.float() for k, v in ckpt["state_dict"].items()
            if not k.startswith("mlp_output") and k in own and own[k].shape == v.shape}
    model.load_state_dict(body, strict=False)
    return save_checkpoint(out, model, num_classes=num_classes, config=ckpt.get("config"),
                           train_info={"body_from": Path(path).name, "head": f"new, {num_classes} outputs"})


def average_checkpoints(paths, out, *, decode: str | None = None, tta: int | None = None) -> Path:
    """Average the weights of several checkpoints of one network (e.g. the last epochs of a run: the
    mean of late-epoch weights is a cheap, steadier model than any single epoch). The metadata comes
    from the last checkpoint, with ``train_info["averaged_from"]`` listing the inputs; ``decode`` (if given)
    replaces the decoding it records (the choice made on a validation set for the averaged network), ``tta``
    (if given) the test-time views. A single path copies that checkpoint with the new metadata.

    Raises:
        CheckpointError when a file is unreadable or the checkpoints differ in network or classes.
    """
    paths = [Path(p) for p in paths]
    if not paths:
        raise CheckpointError("average_checkpoints: no checkpoints given")
    ckpts = [read_checkpoint(p) for p in paths]
    first = ckpts[0]
    for p, c in zip(paths, ckpts):
        if (c["arch"], c["num_classes"]) != (first["arch"], first["num_classes"]) or \
                c["state_dict"].keys() != first["state_dict"].keys():
            raise CheckpointError(f"{p}: a different network than {paths[0]} ({c['arch']}, {c['num_classes']} "
                                  f"classes); only checkpoints of one network can be averaged")
    model = make_network(first["arch"], first["num_classes"])
    avg = {}
    for k, v in first["state_dict"].items():
        if v.is_floating_point():
            avg[k] = torch.stack([c["state_dict"][k].float() for c in ckpts]).mean(0)
        else:
            avg[k] = ckpts[-1]["state_dict"][k]
    model.load_state_dict(avg)
    last = ckpts[-1]
    info = dict(last.get("train_info") or {})
    info["averaged_from"] = [p.name for p in paths]
    return save_checkpoint(out, model, num_classes=last["num_classes"], config=last.get("config"),
                           class_weights=last.get("class_weights"), merge_mode=last.get("merge_mode", "logit"),
                           train_info=info, decode=decode or last.get("decode", "region"),
                           tta=tta or last.get("tta", 1))
