"""Zivid-like noise: precision, grazing-angle dropouts, specular spots, outliers, determinism."""

import dataclasses

import numpy as np

from lapclip.systems.pointcloud.camera import intrinsics_matrix
from lapclip.systems.pointcloud.config import NoiseConfig
from lapclip.systems.pointcloud.noise import apply_depth_noise, incidence_cosine

K = intrinsics_matrix([320, 200, 460.0, 460.0, 159.5, 99.5])
QUIET = NoiseConfig(specular_spots_mean=0.0, outlier_fraction=0.0)


def _plane(slope_x=0.0):
    """Depth of the plane z = 0.4 + slope_x * x seen by K, (200, 320) float32."""
    u = (np.arange(320) + 0.5 - 159.5) / 460.0  # pixel centres at +0.5
    z = 0.4 / (1.0 - slope_x * u)  # positive for slope_x * u < 1
    return np.tile(z, (200, 1)).astype(np.float32)


def test_precision_is_about_a_tenth_of_a_millimetre():
    depth = _plane()
    noisy = apply_depth_noise(depth, K, QUIET, np.random.default_rng(0))
    ok = np.isfinite(noisy)
    assert ok.mean() > 0.95
    err = (noisy - depth)[ok]
    assert 0.8e-4 < err.std() < 1.2e-4    # range noise of 0.1 mm, slightly less along z
    assert abs(err.mean()) < 1e-5


def _plane_cos(slope_x):
    """Exact |cos| between the plane's normal (-slope_x, 0, 1) and each pixel's ray, (200, 320)."""
    u = (np.arange(320) + 0.5 - 159.5) / 460.0  # pixel centres at +0.5
    v = (np.arange(200) + 0.5 - 99.5) / 460.0
    uu, vv = np.meshgrid(u, v)
    return np.abs(1.0 - slope_x * uu) / (np.hypot(1.0, slope_x) * np.sqrt(uu**2 + vv**2 + 1.0))


def test_grazing_angles_drop_out():
    assert incidence_cosine(_plane(), K)[100, 160] > 0.999
    for slope in (2.0, 2.8):  # incidence from ~50 to ~87 deg across the image (depth stays > 0)
        depth = _plane(slope)
        exact = _plane_cos(slope)
        est = incidence_cosine(depth, K)
        assert np.allclose(est[1:-1, 1:-1], exact[1:-1, 1:-1], atol=1e-3)
        kept = np.isfinite(apply_depth_noise(depth, K, QUIET, np.random.default_rng(0)))[1:-1, 1:-1]
        expected = exact[1:-1, 1:-1] >= np.cos(np.radians(QUIET.grazing_angle_deg))
        assert 0.05 < expected.mean() < 0.95
        assert (kept == expected).mean() > 0.99


def test_specular_spots_and_outliers():
    depth = _plane()
    cfg = NoiseConfig(specular_spots_mean=5.0, outlier_fraction=1e-3)
    noisy = apply_depth_noise(depth, K, cfg, np.random.default_rng(3))
    missing = ~np.isfinite(noisy[1:-1, 1:-1])
    assert 10 < missing.sum() < 0.2 * missing.size   # a few blobs
    far = np.abs(noisy - depth) > 1e-3
    assert 10 <= far.sum() <= 200                      # ~0.1 % outliers of 64,000 pixels
    disabled = apply_depth_noise(depth, K, dataclasses.replace(cfg, enabled=False),
                                 np.random.default_rng(3))
    assert np.array_equal(disabled, depth)


def test_deterministic_per_seed():
    depth = _plane(0.5)
    cfg = NoiseConfig()
    a = apply_depth_noise(depth, K, cfg, np.random.default_rng(7))
    b = apply_depth_noise(depth, K, cfg, np.random.default_rng(7))
    c = apply_depth_noise(depth, K, cfg, np.random.default_rng(8))
    assert np.array_equal(a, b, equal_nan=True)
    assert not np.array_equal(a, c, equal_nan=True)
