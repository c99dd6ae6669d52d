"""``lapclip evaluate --data DIR [--weights FILE] --json OUT``: perception metrics on a dataset.

Keys (docs/architecture.md): n_clouds, miou, target_miou, spline_found_rate, chamfer_mm, success_rate,
per_target; plus pooled_miou / pooled_target_miou (the reference's pooled convention), iou_rule,
segmenter_ms_mean and model_id. See lapclip.diagrams.experiments.evaluate for the rules.
"""

from __future__ import annotations

import argparse
import json
import sys

from lapclip.diagrams.cli.errors import UserError, user_errors


def add_evaluate_arguments(parser: argparse.ArgumentParser) -> None:
    from lapclip.systems.segmenter.config import DECODINGS

    parser.add_argument("--data", required=True, help="folder of sample_*.npz files")
    parser.add_argument("--weights", default=None, help="segmenter checkpoint (default: the shipped weights)")
    parser.add_argument("--json", required=True, help="where to write the metrics JSON")
    parser.add_argument("--oracle", action="store_true",
                        help="use ground-truth labels (OracleSegmenter): the localizer alone, also scored against "
                             "the true centrelines (chamfer_centreline_mm_median, ...)")
    parser.add_argument("--merge", default="", choices=["", "logit", "probability", "raw_argmax"],
                        help="inference merge mode (default: as the checkpoint was trained)")
    parser.add_argument("--decode", default="", choices=("",) + DECODINGS,
                        help="labels: one contiguous target region per vessel where the network's evidence is "
                             "(region), the same window on the middle of the predicted vessel (middle), "
                             "per-point argmax, argmax with the training's class weights divided out to the "
                             "power 0.5 (debiased), or those regions grown to 60 mm where short (completed) "
                             "(default: what the checkpoint records, else region)")
    parser.add_argument("--tta", type=int, default=0,
                        help="test-time views whose probabilities are averaged: the cloud and N - 1 fixed "
                             "rotations (1: one pass; default 0: what the checkpoint records, else 1)")
    parser.add_argument("--figure", default=None, help="also draw the first clouds (truth vs prediction) to this PNG")
    parser.add_argument("--limit", type=int, default=0, help="evaluate only the first N clouds")
    parser.add_argument("--no-splines", action="store_true", help="skip the localizer's spline metrics")
    parser.add_argument("--threads", type=int, default=2, help="torch threads (default 2)")


@user_errors("evaluate", OSError, ValueError)  # CheckpointError is a ValueError
def run_evaluate(args: argparse.Namespace) -> int:
    from pathlib import Path

    from lapclip.diagrams.cli.outputs import refuse_unwritable_file
    from lapclip.diagrams.experiments.evaluate import evaluate_dataset, write_json
    from lapclip.diagrams.experiments.generate import check_samples_match_manifest
    from lapclip.systems.segmenter.config import SegmenterConfig
    from lapclip.systems.segmenter.segmenter import OracleSegmenter, Segmenter

    if not Path(args.data).is_dir():
        raise UserError(f"{args.data}: no such folder")
    if args.limit < 0:
        raise UserError(f"--limit must be >= 0, got {args.limit}")
    refuse_unwritable_file(args.json, "--json")      # before the work, not after it
    if args.figure:
        refuse_unwritable_file(args.figure, "--figure")
    check_samples_match_manifest(args.data)
    cfg = SegmenterConfig(merge_mode=args.merge, threads=args.threads, decode=args.decode, tta=args.tta)
    seg = OracleSegmenter() if args.oracle else Segmenter(cfg, weights=args.weights)
    res = evaluate_dataset(args.data, segmenter=seg, limit=args.limit, spline_metrics=not args.no_splines,
                           progress=sys.stderr.isatty(), figure=args.figure)
    if args.oracle:  # the fit compares with itself; the true centreline is the meaningful reference
        from lapclip.diagrams.experiments.bench_localizer import evaluate_ground_truth

        gt = evaluate_ground_truth(args.data, limit=args.limit or None)
        res.update({k: v for k, v in gt.items() if "centreline" in k})
    write_json(args.json, res)
    short = {k: res[k] for k in ("n_clouds", "miou", "target_miou", "spline_found_rate", "chamfer_mm",
                                 "success_rate", "target_miou_any_identity", "success_rate_any_identity")
             if k in res} | {k: v for k, v in res.items() if "centreline" in k}
    print(json.dumps(short))
    return 0
