"""``lapclip phantom --seed S --kind phantom|synthetic --out DIR``: one procedural phantom directory.

The directory (phantom.json + OBJ meshes, docs/architecture.md "User phantoms") is what ``lapclip simulate
--phantom DIR`` and ``lapclip generate --phantom DIR`` read; the builder is lapclip.models.phantom.builder.
"""

from __future__ import annotations

import argparse
import time
from pathlib import Path

from lapclip.diagrams.cli.errors import user_errors
from lapclip.models.phantom.builder import KINDS, build_phantom


def add_phantom_arguments(parser: argparse.ArgumentParser) -> None:
    """Add the build-phantom options to a parser (or a subcommand's parser)."""
    parser.add_argument("--seed", type=int, default=0, help="random seed (non-negative integer)")
    parser.add_argument("--kind", choices=KINDS, default="phantom",
                        help="phantom: 5 mm vessels and the RCM ring; synthetic: 2-4 mm vessels")
    parser.add_argument("--out", type=Path, required=True, help="output phantom directory")
    parser.add_argument("--clips", type=int, default=None,
                        help="number of already placed clips (0-6; default: random 0-5)")


@user_errors("phantom", ValueError)  # PhantomError, MeshError are ValueErrors
def run_phantom(args: argparse.Namespace) -> int:
    """Build one phantom into args.out; print a one-line summary. Returns the exit status."""
    t0 = time.perf_counter()
    phantom = build_phantom(args.seed, args.kind, args.out, n_clips=args.clips)
    lengths = ", ".join(f"{n} {v.length * 1e3:.0f} mm (d {2e3 * v.radius:.1f} mm)"
                        for n, v in phantom.vessels.items())
    n_meshes = sum(len(m) for m in phantom.meshes.values())
    print(f"wrote {args.out / 'phantom.json'}: {phantom.kind} seed {phantom.seed}, {n_meshes} meshes, "
          f"{lengths}, {len(phantom.clips)} clips, {time.perf_counter() - t0:.2f} s")
    return 0
