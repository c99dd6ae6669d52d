"""`lapclip bench`: every speed figure of docs/architecture.md, measured in one run on the same inputs.

Each stage provides its own ``bench_<stage>()`` beside its code; this module calls them, adds the
whole-pipeline figures (perception on one Zivid-like capture of the Sim bench, and the real-time factor
of the six-clip procedure, perception included) and writes one JSON. A figure whose stage is missing
or fails is null, with the reason under "errors".
"""

from __future__ import annotations

import os
import statistics
import time

KEYS = ("segmenter_ms_p50", "segmenter_tta8_ms_p50", "segmenter_reference_ms_p50", "localizer_ms_p50",
        "perception_ms_p50", "qp_solve_ms_p50", "controller_step_ms_p50", "plan_ms_p50", "clearance_ms_p50",
        "registration_ms_p50", "sim_realtime_factor",
        "generate_clouds_per_s", "train_step_ms", "train_step_reference_ms", "reachability_planned_of_ik")


def _machine() -> dict:
    from importlib.metadata import version

    import torch

    return {"cores": os.cpu_count(), "torch_threads": torch.get_num_threads(), "torch": torch.__version__,
            "drake": version("drake")}


def bench_perception(scenario, repeats: int = 5) -> dict:
    """preprocess + segment + localize on one capture of the station's camera (ms, p50)."""
    from lapclip.diagrams.station import HoldStill, MakeStation
    from lapclip.systems.localizer.system import localize_segmentation
    from lapclip.systems.pointcloud.source import cloud_from_points
    from lapclip.systems.segmenter.segmenter import make_segmenter

    station = MakeStation(scenario)
    _, context = HoldStill(station, scenario, 0.01)
    raw = station.GetOutputPort("camera.point_cloud").Eval(context).xyzs().T.copy()
    X_WC = station.GetOutputPort("camera.X_WC").Eval(context)
    segmenter = make_segmenter(scenario.segmenter)
    times, n_points = [], 0
    for _ in range(repeats):
        t0 = time.perf_counter()
        cloud = cloud_from_points(raw, X_WC, scenario.preprocess, capture_id=0)
        seg = segmenter.segment_cloud(cloud)
        localize_segmentation(seg, scenario.localizer)
        times.append(time.perf_counter() - t0)
        n_points = len(cloud.points)
    from lapclip.diagrams.experiments.bench_calibration import bench_registration
    from lapclip.diagrams.experiments.bench_rcm import bench_clearance

    return {"perception_ms_p50": 1e3 * statistics.median(times), "perception_raw_points": int(len(raw)),
            "perception_cloud_points": int(n_points), **bench_clearance(scenario, cloud),
            **bench_registration(scenario, raw, X_WC)}


def bench_procedure(scenario) -> dict:
    """Simulated seconds per wall second of the whole six-clip procedure (perception included)."""
    from lapclip.diagrams.procedure import RunProcedure

    report = RunProcedure(scenario, out_dir=None, quiet=True)
    return {"sim_realtime_factor": report["sim_s"] / report["wall_s"],
            "procedure_clips": f"{report['success_count']}/{report['clip_count']}",
            "procedure_sim_s": report["sim_s"], "procedure_wall_s": report["wall_s"]}
