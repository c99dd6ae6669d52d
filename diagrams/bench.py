"""`lapclip bench`: every speed figure of architecture.md, measured in one run on the same inputs.

Each stage provides its own ``bench_<stage>()`` beside its code; this module calls them, adds the
whole-pipeline figures (perception on one Zivid-like capture of the Sim bench, and the real-time factor
of the six-clip procedure, perception included) and writes one JSON. A figure whose stage is missing
or fails is null, with the reason under "errors".
"""

from __future__ import annotations

import argparse
import json
import os
import statistics
import sys
import time
import traceback
from pathlib import Path

KEYS = ("segmenter_ms_p50", "segmenter_tta8_ms_p50", "segmenter_reference_ms_p50", "localizer_ms_p50",
        "perception_ms_p50", "qp_solve_ms_p50", "controller_step_ms_p50", "plan_ms_p50", "sim_realtime_factor",
        "generate_clouds_per_s", "train_step_ms", "train_step_reference_ms", "reachability_planned_of_ik")


def _machine() -> dict:
    from importlib.metadata import version

    import torch

    return {"cores": os.cpu_count(), "torch_threads": torch.get_num_threads(), "torch": torch.__version__,
            "drake": version("drake")}


def bench_perception(scenario, repeats: int = 5) -> dict:
    """preprocess + segment + localize on one capture of the station's camera (ms, p50)."""
    from lapclip.systems.localizer.system import localize_segmentation
    from lapclip.systems.pointcloud.source import cloud_from_points
    from lapclip.systems.segmenter.segmenter import make_segmenter

    from .station import HoldStill, MakeStation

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
    return {"perception_ms_p50": 1e3 * statistics.median(times), "perception_raw_points": int(len(raw)),
            "perception_cloud_points": int(n_points)}


def bench_procedure(scenario) -> dict:
    """Simulated seconds per wall second of the whole six-clip procedure (perception included)."""
    from .procedure import RunProcedure

    report = RunProcedure(scenario, out_dir=None, quiet=True)
    return {"sim_realtime_factor": report["sim_s"] / report["wall_s"],
            "procedure_clips": f"{report['success_count']}/{report['clip_count']}",
            "procedure_sim_s": report["sim_s"], "procedure_wall_s": report["wall_s"]}


def add_bench_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--json", required=True, help="write the figures here")
    parser.add_argument("--scenario", default="Sim", help="scenario for the pipeline figures (default Sim)")
    parser.add_argument("--threads", type=int, default=2, help="torch threads (default 2)")
    parser.add_argument("--skip", default="", help="comma-separated stages to skip: "
                        "segmenter,localizer,rcm,reachability,generate,perception,procedure")
    parser.add_argument("--quick", action="store_true", help="fewer repeats (smoke test)")


def run_bench(args) -> int:
    import torch

    from .scenario import LoadScenario
    from .simulate import writable_dir

    out = Path(args.json)
    writable_dir(out.parent if str(out.parent) else ".")
    torch.set_num_threads(args.threads)
    scenario = LoadScenario(scenario_name=args.scenario)
    skip = {s.strip() for s in args.skip.split(",") if s.strip()}
    quick = args.quick
    result = {key: None for key in KEYS}
    errors = {}

    def stage(name, fn):
        if name in skip:
            return
        print(f"bench: {name} ...", file=sys.stderr, flush=True)
        t0 = time.perf_counter()
        try:
            figures = fn()
            result.update({k: v for k, v in figures.items()})
        except Exception as e:  # A missing or broken stage leaves its figures null, with the reason.
            errors[name] = f"{type(e).__name__}: {str(e).splitlines()[0] if str(e) else ''}"
            if os.environ.get("LAPCLIP_DEBUG"):
                traceback.print_exc()
        print(f"bench: {name} done in {time.perf_counter() - t0:.1f} s", file=sys.stderr, flush=True)

    def segmenter():
        from lapclip.systems.segmenter.bench import bench_segmenter

        return bench_segmenter(threads=args.threads, **({"repeats": 3, "train_repeats": 1} if quick else {}))

    def localizer():
        from lapclip.systems.localizer.bench import bench_localizer

        return bench_localizer(**({"repeats": 2} if quick else {}))

    def rcm():
        from lapclip.systems.rcm.bench import bench_rcm

        return bench_rcm(**({"repeats": 1, "steps": 500} if quick else {}))

    def reachability():
        from lapclip.systems.rcm.bench import reachability_sweep

        r = reachability_sweep(ik_seeds=2 if quick else 3)
        return {"reachability_planned_of_ik": r["planned_of_ik_reachable"], "reachability": r}

    def generate():
        from .generate import bench_generate

        return {"generate_clouds_per_s": bench_generate(n=6 if quick else 20, workers=2)}

    stage("segmenter", segmenter)
    stage("localizer", localizer)
    stage("rcm", rcm)
    stage("reachability", reachability)
    stage("generate", generate)
    stage("perception", lambda: bench_perception(scenario, repeats=2 if quick else 5))
    stage("procedure", lambda: bench_procedure(scenario))
    result["machine"] = _machine()
    if errors:
        result["errors"] = errors
    text = json.dumps(result, indent=2, default=float)
    tmp = out.with_suffix(out.suffix + ".tmp")
    tmp.write_text(text)
    tmp.replace(out)
    print(text)
    return 0
