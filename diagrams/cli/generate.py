"""``lapclip generate``: synthetic and phantom point-cloud datasets (diagrams/experiments/generate.py)."""

from __future__ import annotations

import argparse
from pathlib import Path

from lapclip.diagrams.cli.errors import user_errors
from lapclip.diagrams.experiments.generate import PHANTOMS_PER_DATASET, SCENES, generate, parse_shard
from lapclip.diagrams.experiments.views import FAMILIES, RECIPES


def add_generate_arguments(parser: argparse.ArgumentParser) -> None:
    """Arguments of ``lapclip generate``."""
    parser.add_argument("--kind", choices=("synthetic", "phantom"), required=True,
                        help="synthetic (pre-training, 7 classes) or phantom (bench stand-in)")
    parser.add_argument("--count", type=int, required=True, help="number of samples in the dataset")
    parser.add_argument("--seed", type=int, default=0, help="dataset seed (default 0)")
    parser.add_argument("--out", type=Path, required=True, help="output folder")
    parser.add_argument("--shard", default="0/1", help="i/n: make every n-th sample from i (default 0/1)")
    parser.add_argument("--workers", type=int, default=1, help="processes (default 1)")
    parser.add_argument("--phantom", type=Path, default=None,
                        help="user phantom directory (phantom.json + meshes), --kind phantom only")
    parser.add_argument("--family", choices=FAMILIES, default="procedural",
                        help="phantom kind: procedural builder (default), the builder with the wide "
                             "recipe's anatomy (wide), the independent rodlet, tray or catenary recipes (test "
                             "families, never for training), or the phantom grammar (a new structure per "
                             "phantom, drawn 3D cameras anywhere on the hemisphere; use --phantoms COUNT)")
    parser.add_argument("--recipe", choices=RECIPES, default="wide",
                        help="synthetic kind: wide (default, generator version 4) or version 2's narrow set")
    parser.add_argument("--phantoms", type=int, default=PHANTOMS_PER_DATASET,
                        help=f"--kind phantom: distinct phantoms the samples cycle through (default "
                             f"{PHANTOMS_PER_DATASET}; phantom seeds SEED*1000 + i %% N)")
    parser.add_argument("--no-progress", action="store_true", help="no progress bar")
    parser.add_argument("--scene", choices=SCENES, default="procedural", help=argparse.SUPPRESS)


@user_errors("generate", ValueError, OSError)
def run_generate(args: argparse.Namespace) -> int:
    """Run ``lapclip generate``; one-line error and exit status 2 on bad input."""
    shard = parse_shard(args.shard)
    m = generate(args.kind, args.count, args.seed, args.out, shard=shard, workers=args.workers,
                 phantom_dir=args.phantom, progress=not args.no_progress,
                 scene=getattr(args, "scene", "procedural"), family=args.family, recipe=args.recipe,
                 phantoms=args.phantoms)
    rate = m["clouds_per_s"]
    print(f"{m['samples_written']} written, {m['samples_skipped']} already there, "
          f"{m['points_per_sample']['mean']:.0f} points per cloud"
          + (f", {rate:.2f} clouds/s" if rate else "") + f" -> {args.out}")
    return 0
