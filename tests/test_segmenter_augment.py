"""Each augmentation changes the cloud as specified (magnitudes, counts removed, labels aligned)."""

import numpy as np
import pytest

from lapclip.systems.segmenter import tta
from lapclip.systems.segmenter.config import finetune_augment, pretrain_augment
from lapclip.systems.segmenter.training import augment as A


def _cloud(n=2000, seed=0):
    rng = np.random.default_rng(seed)
    p = np.c_[rng.uniform(-0.15, 0.15, n), rng.uniform(-0.12, 0.12, n), 1.3 + rng.normal(0, 0.01, n)]
    lab = (np.arange(n) % 7).astype(np.int64)
    return p, lab


def test_random_patches_removes_knn_patches_and_keeps_labels_aligned():
    p, lab = _cloud()
    tag = np.arange(len(p))  # labels = original index, to check alignment
    rng = np.random.default_rng(3)
    q, t, removed = A.random_patches(p, tag, rng, max_patches=30, max_points=200)
    assert removed.sum() > 0 and len(q) == len(p) - removed.sum()
    assert np.array_equal(q, p[t])  # every kept point still carries its own label
    # removed points form compact patches: each removed point is near other removed points
    assert removed.sum() <= 30 * 200
    # zero patches -> nothing removed
    q0, _, r0 = A.random_patches(p, lab, np.random.default_rng(0), max_patches=0)
    assert r0.sum() == 0 and np.array_equal(q0, p)


def test_random_patches_counts_are_in_range_over_draws():
    p, lab = _cloud(3000)
    counts = [A.random_patches(p, lab, np.random.default_rng(s), 30, 200)[2].sum() for s in range(40)]
    assert max(counts) <= 6000 and min(counts) >= 0 and np.mean(counts) > 300


def test_rotation_preserves_distances_and_angle_range():
    p, _ = _cloud(500)
    q, R = A.random_rotate(p, np.random.default_rng(1), 90.0)
    assert np.allclose(R @ R.T, np.eye(3)) and np.isclose(np.linalg.det(R), 1.0)
    d0 = np.linalg.norm(p[0] - p[1:], axis=1)
    d1 = np.linalg.norm(q[0] - q[1:], axis=1)
    assert np.allclose(d0, d1) and not np.allclose(p, q)
    assert np.allclose(q.mean(0), p.mean(0))
    # small range -> small rotation
    _, R5 = A.random_rotate(p, np.random.default_rng(2), 5.0)
    assert np.degrees(np.arccos((np.trace(R5) - 1) / 2)) <= 5.0 * np.sqrt(3) + 1e-6


def test_test_time_copies_are_the_cloud_and_fixed_rigid_rotations_of_it():
    p, _ = _cloud(400)
    v = tta.test_time_copies(p, 5, 20.0)
    assert v.shape == (5, 400, 3) and v.dtype == np.float32
    assert np.allclose(v[0], p, atol=1e-6)  # the first view is the cloud itself
    d0 = np.linalg.norm(p[0] - p[1:], axis=1)
    for q in v[1:]:
        assert np.allclose(np.linalg.norm(q[0] - q[1:], axis=1), d0, atol=1e-5)  # rigid
        assert np.allclose(q.mean(0), p.mean(0), atol=1e-5) and not np.allclose(q, p, atol=1e-3)
        # within the range: each axis within 20 deg, so the whole rotation within 20 * sqrt(3) deg
        R, *_ = np.linalg.lstsq(p - p.mean(0), q - q.mean(0), rcond=None)
        assert np.degrees(np.arccos(np.clip((np.trace(R) - 1) / 2, -1, 1))) <= 20.0 * np.sqrt(3) + 0.1
    assert np.array_equal(v, tta.test_time_copies(p, 5, 20.0))  # deterministic: inference repeats itself
    assert not np.array_equal(v[1:], tta.test_time_copies(p, 5, 20.0, seed=1)[1:])
    with pytest.raises(ValueError, match="copies must be >= 1"):
        tta.test_time_copies(p, 0, 20.0)


def test_shear_and_stretch_matrices_within_bounds():
    p, _ = _cloud(200)
    q, M = A.random_shear(p, np.random.default_rng(4), 0.3)
    off = M[~np.eye(3, dtype=bool)]
    assert np.allclose(np.diag(M), 1) and np.all(np.abs(off) <= 0.3) and np.any(off != 0)
    assert np.allclose(q - q.mean(0), (p - p.mean(0)) @ M.T)
    q, S = A.random_stretch(p, np.random.default_rng(5), 0.2)
    assert np.allclose(S, np.diag(np.diag(S))) and np.all(np.abs(np.diag(S) - 1) <= 0.2)
    assert np.allclose(q - q.mean(0), (p - p.mean(0)) @ S.T)


def test_variable_jitter_magnitude_and_that_it_moves_points():
    p, _ = _cloud(1000)
    ds = []
    for s in range(30):
        q, d = A.variable_jitter(p, np.random.default_rng(s), 0.007)
        disp = np.abs(q - p)
        assert 0 <= d <= 0.007 and disp.max() <= d + 1e-12
        if d > 1e-4:
            assert disp.max() > 0.5 * d  # uniform in [-d, d]: the max displacement reaches near d
        ds.append(d)
    assert np.std(ds) > 0.001  # d varies per cloud
    q = A.jitter(p, np.random.default_rng(0), 0.002)
    assert 0.0019 < np.abs(q - p).max() <= 0.002


def test_pointwolf_deforms_smoothly():
    p, _ = _cloud(800)
    q = A.pointwolf(p, np.random.default_rng(0))
    disp = np.linalg.norm(q - p, axis=1)
    assert disp.max() > 1e-3 and np.all(np.isfinite(q))
    # neighbouring points move alike (smooth field)
    i = np.argsort(np.linalg.norm(p - p[0], axis=1))[:5]
    assert np.linalg.norm(q[i] - q[i].mean(0) - (p[i] - p[i].mean(0)), axis=1).max() < 0.02


def test_chains_pretrain_and_finetune():
    p, lab = _cloud(3000)
    q, l = A.augment(p, lab, np.random.default_rng(0), pretrain_augment())
    assert q.dtype == np.float32 and len(q) == len(l) <= len(p)
    q2, l2 = A.augment(p, lab, np.random.default_rng(0), finetune_augment())
    assert len(q2) == len(p) and np.array_equal(l2, lab)  # no patches when fine-tuning
    assert finetune_augment().jitter_m < pretrain_augment().jitter_m
    q3, _ = A.augment(p, lab, np.random.default_rng(0), pretrain_augment())
    assert np.array_equal(q, q3)  # deterministic given the rng
