"""``lapclip ablate TABLE``: the seed paper's ablation tables, re-run on our data (diagrams/experiments/ablate.py)."""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

from lapclip.diagrams.cli.errors import user_errors
from lapclip.diagrams.cli.exitcodes import EXIT_USER_ERROR
from lapclip.diagrams.experiments.ablate import AblateError, AblateSettings, collect, run_one, runs_of, summary_figure


def add_ablate_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("table", help="merging | augmentation | depth | data-size | regression "
                                      "(summary --collect: all tables in one figure)")
    parser.add_argument("--seeds", type=int, default=5, help="fine-tuning seeds per variant (the paper: 20)")
    parser.add_argument("--out", type=Path, default=Path("runs/ablate"), help="output folder (resumable)")
    parser.add_argument("--ft-data", type=Path, default=None, help="the 60 three-label fine-tuning clouds (required)")
    parser.add_argument("--test-data", type=Path, default=None, help="held-out clouds of the test family (required)")
    parser.add_argument("--init", type=Path, default=None,
                        help="the shared pre-trained weights (default models/weights/ptnet_synthetic.pt)")
    parser.add_argument("--synthetic", type=Path, default=None, help="synthetic set for the variants' own pre-training")
    parser.add_argument("--epochs", type=int, default=30, help="fine-tuning epochs (default 30)")
    parser.add_argument("--pretrain-epochs", type=int, default=4, help="epochs of a variant's own pre-training")
    parser.add_argument("--pretrain-init", type=Path, default=None,
                        help="warm start of a variant's own pre-training (its head is re-made for 3 classes); "
                             "default: from random weights")
    parser.add_argument("--pretrain-points", type=int, default=5500, help="points per cloud in that pre-training")
    parser.add_argument("--points", type=int, default=7000)
    parser.add_argument("--threads", type=int, default=2)
    parser.add_argument("--max-steps", type=int, default=0, help="steps per epoch (smoke runs)")
    parser.add_argument("--device", default="auto", choices=["auto", "cpu", "cuda"])
    parser.add_argument("--shard", default="0/1", help="i/n: run every n-th (variant, seed) from i")
    parser.add_argument("--collect", action="store_true", help="only build the table from the runs on disk")
    parser.add_argument("--figure", type=Path, default=None,
                        help="summary: where to write it (default OUT/summary.png)")


@user_errors("ablate", ValueError, OSError)  # AblateError is a ValueError
def run_ablate(args: argparse.Namespace) -> int:
    from lapclip.diagrams.experiments.generate import parse_shard

    if args.table == "summary":
        if not args.collect:
            raise AblateError("summary only draws what is on disk: add --collect")
        path = args.figure or args.out / "summary.png"
        print(f"{', '.join(summary_figure(args.out, path))} -> {path}")
        return 0
    for name, v in (("--seeds", args.seeds), ("--epochs", args.epochs), ("--points", args.points)):
        if v < 1:
            raise AblateError(f"{name} must be >= 1, got {v}")
    runs = runs_of(args.table, args.seeds)
    if args.collect:
        result = collect(args.out, args.table)
        print((args.out / args.table / "table.md").read_text(), end="")
        return 0 if result["rows"] else EXIT_USER_ERROR
    i, n = parse_shard(args.shard)
    init = args.init
    if init is None:
        from lapclip.systems.segmenter.segmenter import resolve_weights
        init = resolve_weights("ptnet_synthetic.pt")
    for d, what in ((args.ft_data, "--ft-data"), (args.test_data, "--test-data")):
        if d is None:
            raise AblateError(f"{what} DIR is required")
        if not Path(d).is_dir():
            raise AblateError(f"{what} {d}: no such folder")
    if args.pretrain_init is not None and not Path(args.pretrain_init).is_file():
        raise AblateError(f"--pretrain-init {args.pretrain_init}: no such file")
    st = AblateSettings(args.table, args.out, args.ft_data, args.test_data, Path(init), args.synthetic,
                        args.pretrain_init, args.seeds, args.epochs, args.pretrain_epochs, args.points,
                        args.threads, args.max_steps, args.device, args.pretrain_points)
    mine = runs[i::n]
    for k, (variant, seed) in enumerate(mine):
        print(f"[{k + 1}/{len(mine)}] {args.table}: {variant.name}, seed {seed}", file=sys.stderr, flush=True)
        r = run_one(st, variant, seed)
        print(f"    success {r['success_rate']}, target mIoU {r['target_miou']}", file=sys.stderr, flush=True)
    if n == 1:
        collect(args.out, args.table)
        print((args.out / args.table / "table.md").read_text(), end="")
    return 0
