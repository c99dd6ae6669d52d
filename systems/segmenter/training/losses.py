"""The fine-tuning losses, on the merged 3-way scores of ``segmenter/merging.py``.

A 7-output network (docs/architecture.md classes) is fine-tuned on 3-label data (0 background, 1 target duct,
2 target artery) by merging the background-like classes {0, 3, 4, 5, 6} into one logit:

- ``"logit"`` (LogitMerging, the paper's default): merged = sum of the merged classes' raw logits.
- ``"probability"`` (ProbabilityMerging): merged = logsumexp of them, i.e. their probabilities are summed.

Inference uses the same merged 3-way scores (``merged_scores``) the fine-tuning trained, so training and
inference agree (the reference code inferred with a raw 7-way argmax and then mapped labels >= 3 to 0;
that behaviour is available as mode ``"raw_argmax"``). A network with 3 outputs needs no merging
(mode ``"none"``).
"""

from __future__ import annotations

import numpy as np
import torch
import torch.nn.functional as F

from lapclip.systems.segmenter.merging import MERGED_CLASSES, merge_logits


def class_weights(counts, power: float = 1.0) -> torch.Tensor:
    """Inverse-frequency class weights, normalized to sum 1: w = freq**-power / sum(freq**-power).

    power = 1 is the paper's w = 1/freq; smaller powers soften the weighting (0 = unweighted).

    Args:
        counts: (C,) point counts per class over the TRAINING split only. Classes with zero count get
            weight 0 (they cannot occur in the targets anyway).
        power: exponent of the inverse frequency.
    Returns:
        (C,) float32 weights.
    """
    c = torch.as_tensor(np.asarray(counts, dtype=np.float64))
    freq = c / c.sum().clamp_min(1.0)
    w = torch.where(c > 0, freq.clamp_min(1e-300) ** (-power), torch.zeros_like(freq))
    return (w / w.sum().clamp_min(1e-300)).to(torch.float32)


def weighted_ce(logits: torch.Tensor, labels: torch.Tensor, weights: torch.Tensor | None) -> torch.Tensor:
    """Class-weighted cross entropy, mean over points normalized by the summed target weights (as torch).

    Args:
        logits: (B, N, C). labels: (B, N) int64. weights: (C,) or None.
    """
    return F.cross_entropy(logits.reshape(-1, logits.shape[-1]), labels.reshape(-1), weight=weights)


def finetune_loss(logits: torch.Tensor, labels3: torch.Tensor, weights3: torch.Tensor | None,
                  mode: str = "logit") -> torch.Tensor:
    """Weighted CE of the merged 3-way logits against 3-label targets (labels in {0, 1, 2})."""
    if logits.shape[-1] == 3:
        return weighted_ce(logits, labels3, weights3)
    return weighted_ce(merge_logits(logits, mode), labels3, weights3)


def align_teacher_identity(teacher_p7: torch.Tensor, labels3: torch.Tensor) -> torch.Tensor:
    """Swap the teacher's duct/artery classes (1 <-> 2, 5 <-> 6) per cloud where they disagree with the
    fine-tuning labels' convention.

    On identical tubes the identity is the phantom's convention: a pre-trained model may call the
    labelled target duct "artery". Per cloud, the labelled target points vote: sum over label-1 points of
    (p1 + p5) - (p2 + p6) plus sum over label-2 points of (p2 + p6) - (p1 + p5); a negative vote swaps.

    Args:
        teacher_p7: (B, N, 7) teacher probabilities. labels3: (B, N) labels in {0, 1, 2}.
    Returns:
        (B, N, 7) probabilities in the labels' convention.
    """
    duct = teacher_p7[..., 1] + teacher_p7[..., 5]
    art = teacher_p7[..., 2] + teacher_p7[..., 6]
    vote = ((duct - art) * (labels3 == 1) + (art - duct) * (labels3 == 2)).sum(-1)
    swapped = teacher_p7[..., [0, 2, 1, 3, 4, 6, 5]]
    return torch.where((vote < 0)[:, None, None], swapped, teacher_p7)


def keep_classes_loss(logits: torch.Tensor, teacher_p7: torch.Tensor) -> torch.Tensor:
    """KL(teacher || student) of the distribution *within* the merged classes {0, 3, 4, 5, 6}.

    The merged 3-label loss constrains only the merged background score, so the split of it into
    background, gallbladder, fat and the vessels' non-target parts drifts freely during fine-tuning and
    region decoding (which reads the vessel classes) collapses. This term holds that split to the
    pre-trained model (mean over points); it leaves the target classes to the 3-label loss.

    Args:
        logits: (B, N, 7) student logits. teacher_p7: (B, N, 7) teacher probabilities (no grad).
    """
    idx = list(MERGED_CLASSES)
    log_q = torch.log_softmax(logits[..., idx], -1)
    t = teacher_p7[..., idx]
    t = t / t.sum(-1, keepdim=True).clamp_min(1e-12)
    return (t * (torch.log(t.clamp_min(1e-12)) - log_q)).sum(-1).mean()
