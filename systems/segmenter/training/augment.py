"""Training augmentations with the paper's semantics, in metric units (numpy, seeded Generator).

Each function takes ``points`` (N, 3) float (metres, camera frame C) and, where points are removed,
``labels`` (N,), and a ``numpy.random.Generator``; it returns new arrays (inputs are not modified).
Geometric transforms act about the cloud's centroid (the reference applied them after centring).

Unit conversion. The reference augmented per-cloud L-infinity-normalized coordinates; 1 normalized unit is
about 0.18 m for the real phantom crop (360 x 250 mm, docs/reference/seed-code.md "Augmentations"). In metres:
- VariableJitter d_max 0.04 units -> 7 mm (pre-training), 0.01 units -> 1.8 mm (fine-tuning);
- PointWOLF sigma 0.5 units -> 0.09 m, t_max 0.25 units -> 0.045 m.
Rotations, shear and stretch are dimensionless.

Parameter semantics (explicit, documented choices; see AugmentConfig):
- RandomPatches: n ~ U{0..max_patches} patches (paper: 0-30; reference code 0-19), each with its own
  k ~ U{0..max_points} (paper: 0-200), centred on distinct random points; the union of the patches'
  k nearest neighbours (centre included) is removed. Pre-training only.
- Rotations: one per axis, x then y then z, angle U[-deg, deg] (the reference's symmetric range).
- Shear: 3x3 with unit diagonal and each off-diagonal entry U[-s, s].
- Stretch: diagonal, entries U[1 - f, 1 + f].
- VariableJitter: per cloud d ~ U[0, d_max], then per point and axis U[-d, d]. Standard jitter: d = d_max.

Order (as the reference): PointWOLF, RandomPatches, rotations, shear, stretch, jitter.
"""

from __future__ import annotations

import numpy as np

from lapclip.systems.segmenter.config import AugmentConfig
from lapclip.systems.segmenter.tta import about_centroid, random_rotation, rotation_matrix

METRES_PER_NORMALIZED_UNIT = 0.18  # real phantom crop (docs/reference/seed-code.md "Augmentations")


def random_patches(points, labels, rng: np.random.Generator, max_patches: int = 30, max_points: int = 200,
                   min_keep: int = 64):
    """Remove up to max_patches kNN patches. Returns (points, labels, removed_mask (N,) bool).

    At least ``min_keep`` points always remain (patches stop being applied once that would be violated).
    """
    points = np.asarray(points)
    N = len(points)
    removed = np.zeros(N, bool)
    n = int(rng.integers(0, max_patches + 1)) if max_patches > 0 else 0
    if n == 0 or N == 0:
        return points.copy(), np.asarray(labels).copy(), removed
    centres = rng.choice(N, size=min(n, N), replace=False)
    for c in centres:
        k = int(rng.integers(0, max_points + 1))
        if k == 0:
            continue
        d2 = ((points - points[c]) ** 2).sum(1)
        k = min(k, N)
        nn = np.argpartition(d2, k - 1)[:k]
        trial = removed.copy()
        trial[nn] = True
        if N - trial.sum() < min_keep:
            break
        removed = trial
    keep = ~removed
    return points[keep].copy(), np.asarray(labels)[keep].copy(), removed


def random_rotate(points, rng: np.random.Generator, max_deg: float = 90.0):
    """Rotations about x, then y, then z (through the centroid), each angle U[-max_deg, max_deg].

    Returns (points, R) where R = Rz Ry Rx is the applied rotation.
    """
    R = random_rotation(rng, max_deg)
    return about_centroid(points, R), R


def random_shear(points, rng: np.random.Generator, shear: float = 0.3):
    """Shear with unit diagonal and off-diagonals U[-shear, shear]. Returns (points, M)."""
    M = np.eye(3)
    off = ~np.eye(3, dtype=bool)
    M[off] = rng.uniform(-shear, shear, 6)
    return about_centroid(points, M), M


def random_stretch(points, rng: np.random.Generator, stretch: float = 0.3):
    """Per-axis scale U[1 - stretch, 1 + stretch]. Returns (points, M)."""
    M = np.diag(rng.uniform(1.0 - stretch, 1.0 + stretch, 3))
    return about_centroid(points, M), M


def variable_jitter(points, rng: np.random.Generator, d_max_m: float = 0.007):
    """Per cloud d ~ U[0, d_max]; per point and axis displacement U[-d, d]. Returns (points, d)."""
    d = float(rng.uniform(0.0, d_max_m))
    return np.asarray(points, np.float64) + rng.uniform(-d, d, np.shape(points)), d


def jitter(points, rng: np.random.Generator, d_m: float = 0.007):
    """Standard jitter: per point and axis displacement U[-d, d] with a fixed d."""
    return np.asarray(points, np.float64) + rng.uniform(-d_m, d_m, np.shape(points))


def pointwolf(points, rng: np.random.Generator, num_anchor: int = 4, sigma_m: float = 0.09,
              r_max_deg: float = 10.0, s_max: float = 3.0, t_max_m: float = 0.045):
    """PointWOLF (Kim et al. 2021): smooth blend of random local transforms around FPS anchors.

    Each anchor a_j gets a rotation (per axis U[-r_max, r_max]), a per-axis scale U[1, s_max] (inverted with
    probability 1/2) and a translation U[-t_max, t_max]; point p moves to
    sum_j w_j(p) (R_j S_j (p - a_j) + a_j + t_j) / sum_j w_j(p) with w_j = exp(-|p - a_j|^2 / (2 sigma^2)).
    """
    p = np.asarray(points, np.float64)
    N = len(p)
    if N == 0:
        return p.copy()
    # Deterministic-given-rng FPS for the anchors.
    idx = [int(rng.integers(0, N))]
    d = ((p - p[idx[0]]) ** 2).sum(1)
    for _ in range(1, min(num_anchor, N)):
        idx.append(int(d.argmax()))
        d = np.minimum(d, ((p - p[idx[-1]]) ** 2).sum(1))
    out = np.zeros_like(p)
    wsum = np.zeros(N)
    for a in p[idx]:
        R = np.eye(3)
        for axis in range(3):
            R = rotation_matrix(axis, np.deg2rad(rng.uniform(-r_max_deg, r_max_deg))) @ R
        s = rng.uniform(1.0, s_max, 3)
        s = np.where(rng.random(3) < 0.5, 1.0 / s, s)
        t = rng.uniform(-t_max_m, t_max_m, 3)
        moved = (p - a) @ (R @ np.diag(s)).T + a + t
        w = np.exp(-((p - a) ** 2).sum(1) / (2 * sigma_m ** 2)) + 1e-12
        out += w[:, None] * moved
        wsum += w
    return out / wsum[:, None]


def augment(points, labels, rng: np.random.Generator, cfg: AugmentConfig):
    """Apply the configured chain (module docstring order). Returns (points float32, labels)."""
    p = np.asarray(points, np.float64)
    lab = np.asarray(labels)
    if cfg.pointwolf:
        p = pointwolf(p, rng)
    if cfg.max_patches > 0 and cfg.max_patch_points > 0:
        p, lab, _ = random_patches(p, lab, rng, cfg.max_patches, cfg.max_patch_points)
    if cfg.rotate_deg > 0:
        p, _ = random_rotate(p, rng, cfg.rotate_deg)
    if cfg.shear > 0:
        p, _ = random_shear(p, rng, cfg.shear)
    if cfg.stretch > 0:
        p, _ = random_stretch(p, rng, cfg.stretch)
    if cfg.jitter_m > 0:
        p = variable_jitter(p, rng, cfg.jitter_m)[0] if cfg.variable_jitter else jitter(p, rng, cfg.jitter_m)
    return p.astype(np.float32), lab
