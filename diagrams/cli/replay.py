"""``lapclip replay LOG.mcap|DIR``: re-run perception on a run's recorded clouds and compare."""

from __future__ import annotations

import argparse
import json
import math
from collections.abc import Callable
from pathlib import Path

import numpy as np

from lapclip.diagrams.cli.errors import UserError, user_errors
from lapclip.diagrams.experiments.replay import (
    ReplayError,
    default_localize_fn,
    default_segment_fn,
    exceeds,
    format_table,
    load_captures,
    localizer_config_from_scenario,
    read_scenario_yaml,
    replay_captures,
)
from lapclip.systems.logger.mcap_log import TOPIC_POINTS


def add_replay_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("log", metavar="LOG.mcap|DIR", help="a run's MCAP log, or its output folder (log.mcap)")
    parser.add_argument("--weights", default=None, help="segmenter checkpoint (default: the shipped weights)")
    parser.add_argument("--max-disagreement", type=float, default=1.0, metavar="PCT",
                        help="fail when more than PCT %% of a capture's labels differ from the log (default 1)")
    parser.add_argument("--max-target-shift-mm", type=float, default=1.0, metavar="MM",
                        help="fail when a clip target moved more than MM from the logged one (default 1)")
    parser.add_argument("--no-localize", action="store_true", help="compare segmentations only")
    parser.add_argument("--limit", type=int, default=None, metavar="N", help="replay the first N captures only")
    parser.add_argument("--json", default=None, metavar="OUT", help="also write the per-capture results as JSON")


@user_errors("replay", ReplayError)
def run_replay(args: argparse.Namespace, *, segment_fn: Callable | None = None,
               localize_fn: Callable | None = None) -> int:
    """The command: 0 agreement within the thresholds, 3 exceeded, 1 user mistake (diagrams/cli/exitcodes.py).
    ``segment_fn`` /
    ``localize_fn`` replace the real stages (tests)."""
    captures, read = load_captures(args.log)
    if read.truncated:
        print(f"note: the log ends early (interrupted run); replaying the {len(captures)} complete captures")
    if not captures:
        raise UserError(f"{args.log} holds no clouds on {TOPIC_POINTS}")
    if args.limit is not None:
        captures = captures[:max(0, args.limit)]
    if segment_fn is None:
        segment_fn = default_segment_fn(args.weights)
    if localize_fn is None and not args.no_localize:
        config, note = localizer_config_from_scenario(read_scenario_yaml(args.log))
        print(f"localizing with {note}")
        localize_fn = default_localize_fn(config)
    if args.no_localize:
        localize_fn = None
    results = replay_captures(captures, segment_fn, localize_fn)
    print(format_table(results))
    bad = [r.capture_id for r in results
           if exceeds(r, args.max_disagreement / 100.0, args.max_target_shift_mm / 1000.0)]
    agreements = [r.agreement for r in results if math.isfinite(r.agreement)]
    summary = (f"{len(results)} captures; mean label agreement "
               + (f"{100 * np.mean(agreements):.2f} %" if agreements else "n/a")
               + (f"; beyond thresholds: captures {bad}" if bad else "; all within thresholds"))
    print(summary)
    if args.json:
        Path(args.json).parent.mkdir(parents=True, exist_ok=True)
        Path(args.json).write_text(json.dumps({
            "log": str(args.log), "truncated": read.truncated, "failed_captures": bad,
            "captures": [{"capture_id": r.capture_id, "n_points": r.n_points, "reference": r.reference,
                          "agreement": None if math.isnan(r.agreement) else r.agreement,
                          "gt_accuracy": None if math.isnan(r.gt_accuracy) else r.gt_accuracy,
                          "target_shift_mm": {k: 1000 * v for k, v in r.target_shift_m.items()},
                          "found_mismatch": r.found_mismatch, "reason": r.reason} for r in results]},
            indent=2))
    return 3 if bad else 0
