"""`lapclip bench`: every speed figure of docs/architecture.md, measured in one run on the same inputs.

Each stage provides its own ``bench_<stage>()`` beside its code; this module calls them, adds the
whole-pipeline figures (perception on one Zivid-like capture of the Sim bench, and the real-time factor
of the six-clip procedure, perception included) and writes one JSON. A figure whose stage is missing
or fails is null, with the reason under "errors". Timed figures come as p50 and p90 over their repeats
(``_ms_p50``, ``_ms_p90``); ``machine`` says what else was running (load averages and runnable tasks at the
start and the end).
"""

from __future__ import annotations

import os
import time

import numpy as np

KEYS = ("segmenter_ms_p50", "segmenter_ms_p90", "segmenter_tta8_ms_p50", "segmenter_tta8_ms_p90",
        "segmenter_loaded_ms_p50", "segmenter_loaded_ms_p90", "segmenter_loaded_ratio",
        "segmenter_reference_ms_p50", "localizer_ms_p50", "localizer_ms_p90",
        "perception_ms_p50", "perception_ms_p90", "qp_solve_ms_p50", "qp_solve_ms_p90", "controller_step_ms_p50",
        "controller_step_ms_p90", "plan_ms_p50", "plan_ms_p90", "clearance_ms_p50", "clearance_ms_p90",
        "registration_ms_p50", "registration_ms_p90", "sim_realtime_factor",
        "generate_clouds_per_s", "train_step_ms", "train_step_reference_ms", "reachability_planned_of_ik")


def _machine() -> dict:
    from importlib.metadata import version

    import torch

    return {"cores": os.cpu_count(), "torch_threads": torch.get_num_threads(), "torch": torch.__version__,
            "drake": version("drake")}


def load_now() -> dict:
    """What else is running: the 1-minute load average and the runnable tasks besides this thread."""
    from lapclip.systems.segmenter.threads import runnable_others

    return {"loadavg_1min": os.getloadavg()[0] if hasattr(os, "getloadavg") else None,
            "runnable_others": runnable_others()}


def bench_perception(scenario, repeats: int = 9) -> dict:
    """preprocess + segment + decode + localize on one capture of the station's camera (ms, p50 and p90;
    also each step's p50: ``perception_preprocess_ms_p50``, ``perception_segment_ms_p50``,
    ``perception_localize_ms_p50``; and ``perception_segmenter_threads``, the torch threads the segmenter's
    policy chose, median)."""
    from lapclip.diagrams.station import HoldStill, MakeStation
    from lapclip.systems.localizer.system import localize_segmentation
    from lapclip.systems.pointcloud.source import cloud_from_points
    from lapclip.systems.segmenter.segmenter import make_segmenter

    station = MakeStation(scenario)
    _, context = HoldStill(station, scenario, 0.01)
    raw = station.GetOutputPort("camera.point_cloud").Eval(context).xyzs().T.copy()
    X_WC = station.GetOutputPort("camera.X_WC").Eval(context)
    segmenter = make_segmenter(scenario.segmenter)
    steps = {"total": [], "preprocess": [], "segment": [], "localize": []}
    n_points, threads = 0, []
    for i in range(repeats + 1):  # the first is a warm-up
        t0 = time.perf_counter()
        cloud = cloud_from_points(raw, X_WC, scenario.preprocess, capture_id=0)
        t1 = time.perf_counter()
        seg = segmenter.segment_cloud(cloud)
        t2 = time.perf_counter()
        localize_segmentation(seg, scenario.localizer)
        t3 = time.perf_counter()
        if i:
            for key, dt in (("total", t3 - t0), ("preprocess", t1 - t0), ("segment", t2 - t1),
                            ("localize", t3 - t2)):
                steps[key].append(1e3 * dt)
            threads.append(getattr(segmenter, "last_threads", None) or 0)
        n_points = len(cloud.points)
    from lapclip.diagrams.experiments.bench_calibration import bench_registration
    from lapclip.diagrams.experiments.bench_rcm import bench_clearance

    out = {"perception_ms_p50": float(np.percentile(steps["total"], 50)),
           "perception_ms_p90": float(np.percentile(steps["total"], 90)),
           **{f"perception_{k}_ms_p50": float(np.percentile(v, 50)) for k, v in steps.items() if k != "total"},
           "perception_raw_points": int(len(raw)), "perception_cloud_points": int(n_points),
           "perception_segmenter_threads": int(np.median(threads))}  # its thread policy's choice (threads.py)
    return {**out, **bench_clearance(scenario, cloud), **bench_registration(scenario, raw, X_WC)}


def bench_procedure(scenario) -> dict:
    """Simulated seconds per wall second of the whole six-clip procedure (perception included)."""
    from lapclip.diagrams.procedure import RunProcedure

    report = RunProcedure(scenario, out_dir=None, quiet=True)
    return {"sim_realtime_factor": report["sim_s"] / report["wall_s"],
            "procedure_clips": f"{report['success_count']}/{report['clip_count']}",
            "procedure_sim_s": report["sim_s"], "procedure_wall_s": report["wall_s"]}
