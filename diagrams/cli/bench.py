"""``lapclip bench``: every speed figure (p50 and p90), measured in one run on the same inputs
(diagrams/experiments/bench.py)."""

from __future__ import annotations

import argparse
import json
import os
import sys
import time
import traceback
from pathlib import Path

from lapclip.diagrams.experiments.bench import KEYS, _machine, bench_perception, bench_procedure, load_now


def add_bench_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--json", required=True, help="write the figures here")
    parser.add_argument("--scenario", default="Sim", help="scenario for the pipeline figures (default Sim)")
    parser.add_argument("--threads", type=int, default=2,
                        help="torch threads, at most (default 2; the segmenter takes fewer while CPUs are busy)")
    parser.add_argument("--skip", default="", help="comma-separated stages to skip: "
                        "segmenter,localizer,rcm,reachability,generate,perception,procedure")
    parser.add_argument("--quick", action="store_true", help="fewer repeats (smoke test)")


def run_bench(args) -> int:
    import torch

    from lapclip.diagrams.cli.simulate import writable_dir
    from lapclip.diagrams.scenario import LoadScenario

    out = Path(args.json)
    writable_dir(out.parent if str(out.parent) else ".")
    torch.set_num_threads(args.threads)
    scenario = LoadScenario(scenario_name=args.scenario)
    skip = {s.strip() for s in args.skip.split(",") if s.strip()}
    quick = args.quick
    result = {key: None for key in KEYS}
    errors = {}
    load_start = load_now()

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
        from lapclip.diagrams.experiments.bench_segmenter import bench_segmenter

        return bench_segmenter(threads=args.threads, **({"repeats": 3, "train_repeats": 1} if quick else {}))

    def localizer():
        from lapclip.diagrams.experiments.bench_localizer import bench_localizer

        return bench_localizer(**({"repeats": 2} if quick else {}))

    def rcm():
        from lapclip.diagrams.experiments.bench_rcm import bench_rcm

        return bench_rcm(**({"repeats": 1, "steps": 500} if quick else {}))

    def reachability():
        from lapclip.diagrams.experiments.bench_rcm import reachability_sweep

        r = reachability_sweep(ik_seeds=2 if quick else 3)
        return {"reachability_planned_of_ik": r["planned_of_ik_reachable"], "reachability": r}

    def generate():
        from lapclip.diagrams.experiments.generate import bench_generate

        return {"generate_clouds_per_s": bench_generate(n=6 if quick else 20, workers=2)}

    stage("segmenter", segmenter)
    stage("localizer", localizer)
    stage("rcm", rcm)
    stage("reachability", reachability)
    stage("generate", generate)
    stage("perception", lambda: bench_perception(scenario, repeats=2 if quick else 9))
    stage("procedure", lambda: bench_procedure(scenario))
    result["machine"] = {**_machine(), "load_start": load_start, "load_end": load_now()}
    if errors:
        result["errors"] = errors
    text = json.dumps(result, indent=2, default=float)
    tmp = out.with_suffix(out.suffix + ".tmp")
    tmp.write_text(text)
    tmp.replace(out)
    print(text)
    return 0
