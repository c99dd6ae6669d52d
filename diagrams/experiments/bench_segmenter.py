"""Segmenter speed figures for ``lapclip bench``."""

from __future__ import annotations

import time

import numpy as np
import torch

from lapclip.systems.segmenter.config import SegmenterConfig
from lapclip.systems.segmenter.networks import make_network
from lapclip.systems.segmenter.tta import test_time_copies


def bench_cloud(n: int = 4650, seed: int = 0) -> np.ndarray:
    """A deterministic surface-like cloud (n, 3) in C, metres: a bumpy 0.3 x 0.25 m sheet at 1.35 m depth
    (the phantom's extent and distance) with two 5 mm tubes on it."""
    rng = np.random.default_rng(seed)
    m = n - n // 10
    u = rng.random((m, 2))
    sheet = np.c_[u[:, 0] * 0.3 - 0.15, u[:, 1] * 0.25 - 0.125, 1.35 + 0.02 * np.sin(u[:, 0] * 20)]
    t = rng.random(n - m)
    ang = rng.random(n - m) * 2 * np.pi
    tube_y = np.where(t < 0.5, -0.02, 0.02)
    tubes = np.c_[t * 0.1 - 0.05, tube_y + 0.0025 * np.cos(ang), 1.33 + 0.0025 * np.sin(ang)]
    return np.vstack([sheet, tubes]).astype(np.float32)


def _p50(fn, repeats: int) -> float:
    fn()
    ts = []
    for _ in range(repeats):
        t0 = time.perf_counter()
        fn()
        ts.append(time.perf_counter() - t0)
    return 1e3 * float(np.median(ts))


def bench_segmenter(threads: int = 2, repeats: int = 7, train_repeats: int = 3, n_points: int = 4650,
                    train_batch: int = 8, train_points: int = 4096, include_train: bool = True) -> dict:
    """Inference p50 (one 4,650-point cloud) and training-step p50 (batch 8 x 4,096 points), both networks.

    Returns {"segmenter_ms_p50", "segmenter_tta8_ms_p50" (the ptnet forward of 8 test-time views of the cloud in
    one batch), "segmenter_reference_ms_p50", "train_step_ms", "train_step_reference_ms",
    "torch_threads"} (train keys None when include_train is False). Weights are freshly initialized
    (speed does not depend on them); the same cloud is used for both networks in the same run.
    """
    old = torch.get_num_threads()
    torch.set_num_threads(threads)
    try:
        torch.manual_seed(0)
        x = torch.from_numpy(bench_cloud(n_points)).unsqueeze(0)
        out = {"torch_threads": threads}
        for arch, key in (("ptnet", "segmenter_ms_p50"), ("reference", "segmenter_reference_ms_p50")):
            net = make_network(arch, 7).eval()
            with torch.inference_mode():
                out[key] = _p50(lambda: net(x), repeats)
                if arch == "ptnet":  # ptnet_wide.pt's 8 test-time views, one batch (SegmenterConfig.tta)
                    views = torch.from_numpy(test_time_copies(x[0].numpy(), 8, SegmenterConfig.tta_deg))
                    out["segmenter_tta8_ms_p50"] = _p50(lambda: net(views), max(3, repeats // 2))
        for arch, key in (("ptnet", "train_step_ms"), ("reference", "train_step_reference_ms")):
            if not include_train:
                out[key] = None
                continue
            net = make_network(arch, 7).train()
            opt = torch.optim.Adam(net.parameters(), 5e-4)
            xb = torch.from_numpy(np.stack([bench_cloud(train_points, s) for s in range(train_batch)]))
            yb = torch.randint(0, 7, (train_batch, train_points), generator=torch.Generator().manual_seed(0))

            def step():
                loss = torch.nn.functional.cross_entropy(net(xb).reshape(-1, 7), yb.reshape(-1))
                opt.zero_grad()
                loss.backward()
                opt.step()

            out[key] = _p50(step, train_repeats)
        return out
    finally:
        torch.set_num_threads(old)
