"""Segmenter speed figures for ``lapclip bench``: p50 and p90 of each, alone and beside a busy process."""

from __future__ import annotations

import contextlib
import subprocess
import sys
import time

import numpy as np
import torch

from lapclip.systems.segmenter.config import SegmenterConfig
from lapclip.systems.segmenter.networks import make_network
from lapclip.systems.segmenter.threads import set_inference_threads
from lapclip.systems.segmenter.tta import test_time_copies

# A busy neighbour: one process spinning on one CPU, bounded in time (argv[1] seconds) whatever happens here.
BUSY_CODE = "import sys, time\nend = time.monotonic() + float(sys.argv[1])\nwhile time.monotonic() < end:\n    pass\n"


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


def times_ms(fn, repeats: int, warmup: int = 1) -> list[float]:
    """Wall times of ``repeats`` calls of fn, ms, after ``warmup`` untimed calls."""
    for _ in range(warmup):
        fn()
    ts = []
    for _ in range(repeats):
        t0 = time.perf_counter()
        fn()
        ts.append(1e3 * (time.perf_counter() - t0))
    return ts


def percentiles(key: str, ts) -> dict:
    """{key_p50, key_p90} of the times ts (ms); key without the suffix."""
    return {f"{key}_p50": float(np.percentile(ts, 50)), f"{key}_p90": float(np.percentile(ts, 90))}


@contextlib.contextmanager
def busy_process(seconds: float = 120.0):
    """A process spinning on one CPU beside this one (killed on exit; it ends by itself after ``seconds``)."""
    proc = subprocess.Popen([sys.executable, "-c", BUSY_CODE, str(float(seconds))], stdin=subprocess.DEVNULL,
                            stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    try:
        time.sleep(0.3)  # started and spinning
        if proc.poll() is not None:
            raise RuntimeError(f"the busy process ended at once (exit {proc.returncode})")
        yield proc
    finally:
        proc.kill()
        proc.wait(timeout=10)


def bench_segmenter(threads: int = 2, repeats: int = 15, train_repeats: int = 3, n_points: int = 4650,
                    train_batch: int = 8, train_points: int = 4096, include_train: bool = True,
                    loaded: bool = True) -> dict:
    """Inference and training-step times (p50, p90), both networks, on one 4,650-point cloud.

    Returns (ms): ``segmenter_ms_*`` (ptnet, one view, with the Segmenter's thread policy, threads.py, up to
    ``threads``), ``segmenter_tta8_ms_*`` (8 test-time views, each with its own structure, as the Segmenter runs them:
    ptnet.forward_views, one batch on the native kernels, view by view on torch's operators),
    ``segmenter_tta8_shared_ms_*`` (the 8 views on one structure, SegmenterConfig.tta_shared),
    ``segmenter_tta8_batch_ms_*`` (the 8 views in one batch, ``threads`` threads),
    ``segmenter_torch_ms_*`` (one view on torch's operators, no native kernels: the comparison),
    ``segmenter_loaded_ms_*`` (one view with one busy process beside it, spawned here and killed after) and
    ``segmenter_loaded_ratio`` (its p50 over the alone p50), ``segmenter_loaded_fixed_ms_*`` (the same with
    ``threads`` threads whatever the load), ``segmenter_reference_ms_*``, ``train_step_ms`` and
    ``train_step_reference_ms`` (p50; None when include_train is False), ``segmenter_threads`` (the threads
    the policy chose alone, median) and ``segmenter_loaded_threads``. Weights are freshly initialized (speed
    does not depend on them); the same cloud is used for both networks in the same run.
    """
    old = torch.get_num_threads()
    torch.set_num_threads(threads)
    try:
        torch.manual_seed(0)
        x = torch.from_numpy(bench_cloud(n_points)).unsqueeze(0)
        out = {"torch_threads": threads}
        used: list[int] = []

        def policy():
            used.append(set_inference_threads(threads))

        net = make_network("ptnet", 7).eval()
        views = torch.from_numpy(test_time_copies(x[0].numpy(), 8, SegmenterConfig.tta_deg))
        few = max(3, repeats // 3)
        with torch.inference_mode():
            out |= percentiles("segmenter_ms", times_ms(lambda: (policy(), net(x)), repeats))
            out["segmenter_threads"] = int(np.median(used))
            out |= percentiles("segmenter_tta8_ms", times_ms(lambda: (policy(), net.forward_views(views)), few))
            out |= percentiles("segmenter_tta8_shared_ms",
                               times_ms(lambda: (policy(), net.forward_views(views, shared=True)), few))
            torch.set_num_threads(threads)
            out |= percentiles("segmenter_tta8_batch_ms", times_ms(lambda: net(views), few))
            net.use_native = False
            out |= percentiles("segmenter_torch_ms", times_ms(lambda: (policy(), net(x)), few))
            net.use_native = True
            out["segmenter_native"] = net.kernels(x) is not None
            if loaded:
                used.clear()
                with busy_process():
                    out |= percentiles("segmenter_loaded_ms", times_ms(lambda: (policy(), net(x)), repeats))
                    out["segmenter_loaded_threads"] = int(np.median(used))
                    torch.set_num_threads(threads)
                    out |= percentiles("segmenter_loaded_fixed_ms", times_ms(lambda: net(x), few))
                out["segmenter_loaded_ratio"] = out["segmenter_loaded_ms_p50"] / out["segmenter_ms_p50"]
            torch.set_num_threads(threads)
            ref = make_network("reference", 7).eval()
            out |= percentiles("segmenter_reference_ms", times_ms(lambda: ref(x), few))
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

            out[key] = float(np.median(times_ms(step, train_repeats)))
        return out
    finally:
        torch.set_num_threads(old)
