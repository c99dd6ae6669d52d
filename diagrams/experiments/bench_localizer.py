"""Speed and accuracy figures of the localizer.

* :func:`bench_localizer` -> ``{"localizer_ms_p50", ...}`` for ``lapclip bench``: wall time per target
  region (skeleton + fit + surface correction + targets) on realistic regions: the camera-facing
  surface of a 60 mm long, 5 mm diameter tube (gently curved, at the bench layout's target site, seen
  from the bench camera), voxelised at 3 mm, 0.1 mm noise.
* :func:`evaluate_ground_truth` -> chamfer figures on the ground-truth segmentations of a generated
  dataset (``DIR/sample_*.npz``), i.e. the localizer alone. Run as
  ``python -m lapclip.diagrams.experiments.bench_localizer --data DIR [--json OUT]``.
"""

from __future__ import annotations

import time
from pathlib import Path

import numpy as np

from lapclip.systems.geometry import TARGET_HALF_LENGTH_M, look_at_pose
from lapclip.systems.localizer import synthetic as syn
from lapclip.systems.localizer.config import LocalizerConfig
from lapclip.systems.localizer.localize import localize_vessel
from lapclip.systems.localizer.metrics import localize_and_score, spline_found_rate


def realistic_regions(n: int = 8, seed: int = 0) -> tuple[list[np.ndarray], object]:
    """``n`` realistic target regions (points in C) and the bench camera pose X_WC."""
    X_WC = look_at_pose(syn.BENCH_CAMERA_W, syn.BENCH_LOOK_AT_W)
    X_CW = X_WC.inverse()
    rng = np.random.default_rng(seed)
    regions = []
    for i in range(n):
        bend = rng.uniform(0.05, 0.15)  # radius of curvature, m
        y0 = rng.choice([-0.02, 0.02])
        arc = syn.circle_arc([0.60, y0 - bend, 0.0], bend, z=0.04 + rng.uniform(-0.01, 0.01))
        half = TARGET_HALF_LENGTH_M / bend  # a target region's angle either side, rad
        pts_W, _ = syn.tube_surface(arc, (np.pi / 2 - half, np.pi / 2 + half), radius=0.0025,
                                    p_W_camera=syn.BENCH_CAMERA_W, voxel=0.003, noise_m=0.0001, seed=seed + i)
        regions.append(X_CW.multiply(pts_W.T).T)
    return regions, X_WC


def bench_localizer(repeats: int = 5, n_regions: int = 8, config: LocalizerConfig | None = None) -> dict:
    """Median wall time per target region, ms (one thread of work; numpy's own threads as they are), and
    the median CPU time of this thread (less sensitive to other processes on a shared machine)."""
    config = config or LocalizerConfig()
    regions, X_WC = realistic_regions(n_regions)
    localize_vessel(regions[0], X_WC, "cystic_duct", config)  # warm-up (imports, caches)
    times, cpu = [], []
    for _ in range(repeats):
        for pts in regions:
            t0, c0 = time.perf_counter(), time.thread_time()
            localize_vessel(pts, X_WC, "cystic_duct", config)
            times.append(time.perf_counter() - t0)
            cpu.append(time.thread_time() - c0)
    return {"localizer_ms_p50": float(np.median(times) * 1e3),
            "localizer_ms_p90": float(np.percentile(times, 90) * 1e3),
            "localizer_cpu_ms_p50": float(np.median(cpu) * 1e3),  # this thread's CPU time: robust to a busy machine
            "localizer_region_points": int(np.median([len(r) for r in regions])), "localizer_samples": len(times)}


def _load(path: Path) -> dict:
    try:
        from lapclip.systems.pointcloud.samples import load_sample  # the data engineer's loader
        return load_sample(path)
    except ImportError:
        with np.load(path, allow_pickle=False) as z:
            return {k: (z[k].item() if z[k].ndim == 0 else z[k]) for k in z.files}


def evaluate_ground_truth(data_dir, config: LocalizerConfig | None = None, limit: int | None = None,
                          radius_from_sample: bool = False) -> dict:
    """Localize the ground-truth target regions of every sample of ``data_dir`` and score them.

    The predicted labels are the ground truth (classes 1, 2), so the paper's chamfer compares the
    fit with itself (0) and the meaningful figure is the chamfer to the true centreline.
    Returns:
        {"n_clouds", "spline_found_rate", "chamfer_centreline_visible_mm_median",
         "success_rate_centreline_visible", "chamfer_centreline_mm_median", "chamfer_centreline_mm_mean",
         "chamfer_centreline_mm_max", "success_rate_centreline", "localizer_ms_p50", "per_target"}.
    """
    config = config or LocalizerConfig()
    files = sorted(Path(data_dir).glob("sample_*.npz"))[:limit]
    if not files:
        raise FileNotFoundError(f"no sample_*.npz in {data_dir}")
    per_target, times = [], []
    for f in files:
        s = _load(f)
        t0 = time.perf_counter()
        rows = localize_and_score(s["points"], s["labels"], s, config, radius_from_sample=radius_from_sample)
        times.append((time.perf_counter() - t0) / 4.0)  # 2 vessels x (prediction + reference)
        for r in rows:
            r["file"] = f.name
        per_target += rows
    ch = np.array([r["chamfer_centreline_mm"] for r in per_target], float)
    chv = np.array([r["chamfer_centreline_visible_mm"] for r in per_target], float)
    return {"n_clouds": len(files), "spline_found_rate": spline_found_rate(per_target),
            "chamfer_centreline_visible_mm_median": float(np.nanmedian(chv)) if np.isfinite(chv).any() else None,
            "success_rate_centreline_visible": float(np.mean([r["success_centreline_visible"] for r in per_target])),
            "chamfer_centreline_mm_median": float(np.nanmedian(ch)) if np.isfinite(ch).any() else None,
            "chamfer_centreline_mm_mean": float(np.nanmean(ch)) if np.isfinite(ch).any() else None,
            "chamfer_centreline_mm_max": float(np.nanmax(ch)) if np.isfinite(ch).any() else None,
            "success_rate_centreline": float(np.mean([r["success_centreline"] for r in per_target])),
            "localizer_ms_p50": float(np.median(times) * 1e3), "per_target": per_target}
