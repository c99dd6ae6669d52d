"""The merged 3-way scores shared by fine-tuning and inference.

A 7-output network (docs/architecture.md classes) is fine-tuned on 3-label data (0 background, 1 target
duct, 2 target artery) by merging the background-like classes {0, 3, 4, 5, 6} into one logit:

- ``"logit"`` (LogitMerging, the paper's default): merged = sum of the merged classes' raw logits.
- ``"probability"`` (ProbabilityMerging): merged = logsumexp of them, i.e. their probabilities are summed.

Inference uses the same merged 3-way scores (``merged_scores``) the fine-tuning trained, so training and
inference agree (the reference code inferred with a raw 7-way argmax and then mapped labels >= 3 to 0;
that behaviour is available as mode ``"raw_argmax"``). A network with 3 outputs needs no merging
(mode ``"none"``). The losses built on these scores are in ``training/losses.py``.
"""

from __future__ import annotations

import torch

MERGED_CLASSES = (0, 3, 4, 5, 6)


KEPT_CLASSES = (1, 2)


MERGE_MODES = ("logit", "probability", "raw_argmax", "none")


def merge_logits(logits: torch.Tensor, mode: str = "logit") -> torch.Tensor:
    """Merge 7-class logits (..., 7) into 3-way logits (..., 3) = [background, target duct, target artery].

    Args:
        logits: (..., 7) raw network outputs.
        mode: "logit" (sum of merged logits) or "probability" (logsumexp of merged logits).
    """
    if logits.shape[-1] != 7:
        raise ValueError(f"merge_logits: expected 7 classes, got {logits.shape[-1]}")
    merged = logits[..., list(MERGED_CLASSES)]
    if mode == "logit":
        bg = merged.sum(-1, keepdim=True)
    elif mode == "probability":
        bg = torch.logsumexp(merged, -1, keepdim=True)
    else:
        raise ValueError(f"merge_logits: unknown mode {mode!r} (logit | probability)")
    return torch.cat([bg, logits[..., list(KEPT_CLASSES)]], -1)


def merged_scores(logits: torch.Tensor, mode: str = "logit") -> tuple[torch.Tensor, torch.Tensor]:
    """3-way per-point probabilities and labels for inference.

    Args:
        logits: (..., 7) or (..., 3) raw outputs.
        mode: "logit" | "probability": softmax of the merged logits (matches fine-tuning);
            "raw_argmax": the reference's behaviour: labels = argmax of the raw 7 logits with >= 3 -> 0,
            scores = the 7-way softmax with classes {0, 3..6} summed;
            "none": the network already has 3 outputs.
    Returns:
        scores (..., 3) float32 probabilities, labels (...,) int64 in {0, 1, 2}.
    """
    C = logits.shape[-1]
    if mode == "none" or C == 3:
        if C != 3:
            raise ValueError(f"merged_scores: mode 'none' needs 3 outputs, got {C}")
        p = torch.softmax(logits, -1)
        return p, p.argmax(-1)
    if mode == "raw_argmax":
        p7 = torch.softmax(logits, -1)
        lab = p7.argmax(-1)
        lab = torch.where(lab >= 3, torch.zeros_like(lab), lab)
        p = torch.stack([p7[..., list(MERGED_CLASSES)].sum(-1), p7[..., 1], p7[..., 2]], -1)
        return p, lab
    p = torch.softmax(merge_logits(logits, mode), -1)
    return p, p.argmax(-1)


def decoder_probabilities(logits: torch.Tensor, mode: str = "probability") -> torch.Tensor:
    """7-class probabilities for region decoding that agree with the merge the network was trained with.

    With ProbabilityMerging (and 7-class pre-training) these are the plain softmax. With LogitMerging
    the merged 3-way softmax is what the fine-tuning trained: the plain 7-way softmax of such a network
    says "background" on most target points (a target logit above the *sum* of the five merged logits
    can still be below the largest of them), which made region decoding collapse on logit-merged
    weights. Here p(target duct), p(target artery) and p(merged) come from the merged softmax, and
    p(merged) is split among classes 0, 3, 4, 5, 6 by their own softmax.

    Args:
        logits: (..., 7). mode: the checkpoint's merge mode.
    Returns:
        (..., 7) probabilities summing to 1.
    """
    if mode != "logit":
        return torch.softmax(logits, -1)
    p3 = torch.softmax(merge_logits(logits, "logit"), -1)
    idx = list(MERGED_CLASSES)
    cond = torch.softmax(logits[..., idx], -1)
    out = torch.empty_like(logits)
    out[..., idx] = p3[..., :1] * cond
    out[..., 1], out[..., 2] = p3[..., 1], p3[..., 2]
    return out
