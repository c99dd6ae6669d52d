"""Losses and merged scores against hand-computed values."""

import math

import numpy as np
import pytest
import torch

from lapclip.systems.segmenter import merging
from lapclip.systems.segmenter.training import losses


def test_class_weights_inverse_frequency_normalized():
    w = losses.class_weights([60, 30, 10])
    inv = np.array([1 / 0.6, 1 / 0.3, 1 / 0.1])
    assert np.allclose(w.numpy(), inv / inv.sum())
    assert np.isclose(float(w.sum()), 1.0)
    assert float(losses.class_weights([5, 0, 5])[1]) == 0.0


def test_logit_and_probability_merging_by_hand():
    logits = torch.tensor([[1.0, 2.0, 3.0, 0.5, -1.0, 0.0, 2.0]])
    lm = merging.merge_logits(logits, "logit")
    assert torch.allclose(lm, torch.tensor([[1.0 + 0.5 - 1.0 + 0.0 + 2.0, 2.0, 3.0]]))
    pm = merging.merge_logits(logits, "probability")
    lse = math.log(math.exp(1.0) + math.exp(0.5) + math.exp(-1.0) + math.exp(0.0) + math.exp(2.0))
    assert torch.allclose(pm, torch.tensor([[lse, 2.0, 3.0]]))
    with pytest.raises(ValueError):
        merging.merge_logits(torch.zeros(1, 3))


def test_weighted_ce_by_hand():
    logits = torch.tensor([[[2.0, 0.0, 0.0], [0.0, 1.0, 0.0]]])
    labels = torch.tensor([[0, 1]])
    w = torch.tensor([0.25, 0.75, 0.0])
    l0 = -math.log(math.exp(2) / (math.exp(2) + 2))
    l1 = -math.log(math.e / (math.e + 2))
    expect = (0.25 * l0 + 0.75 * l1) / (0.25 + 0.75)
    assert math.isclose(float(losses.weighted_ce(logits, labels, w)), expect, rel_tol=1e-6)


def test_finetune_loss_uses_merged_logits():
    logits = torch.tensor([[[1.0, 2.0, 3.0, 0.5, -1.0, 0.0, 2.0]]])
    y = torch.tensor([[2]])
    m = torch.tensor([2.5, 2.0, 3.0])
    expect = -(m[2] - torch.logsumexp(m, 0))
    assert math.isclose(float(losses.finetune_loss(logits, y, None, "logit")), float(expect), rel_tol=1e-6)


def test_merged_scores_modes():
    # Raw argmax picks class 3 (-> background 0); merged logit sums make background smaller here.
    logits = torch.tensor([[0.0, 1.0, 0.0, 2.0, -3.0, -3.0, -3.0]])
    p, lab = merging.merged_scores(logits, "logit")
    assert torch.allclose(p.sum(-1), torch.ones(1))
    assert int(lab) == 1  # merged bg logit = 0 + 2 - 9 = -7 < 1
    p_raw, lab_raw = merging.merged_scores(logits, "raw_argmax")
    assert int(lab_raw) == 0
    p7 = torch.softmax(logits, -1)[0]
    assert torch.allclose(p_raw[0], torch.stack([p7[[0, 3, 4, 5, 6]].sum(), p7[1], p7[2]]))
    p3, lab3 = merging.merged_scores(torch.tensor([[0.0, 0.0, 5.0]]), "none")
    assert int(lab3) == 2


def test_class_weights_power_softens():
    w = losses.class_weights([90, 10], power=0.5).numpy()
    inv = np.array([0.9 ** -0.5, 0.1 ** -0.5])
    assert np.allclose(w, inv / inv.sum())
    assert np.allclose(losses.class_weights([90, 10], power=0.0).numpy(), [0.5, 0.5])
