"""Command line for the phantom builder: ``python -m lapclip.models.phantom --seed S --kind K --out DIR``.

The lead wires ``add_build_phantom_arguments`` / ``run_build_phantom`` into ``lapclip`` as a subcommand.
"""

from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path

from lapclip.models.phantom.builder import KINDS, build_phantom
from lapclip.models.phantom.mesh import MeshError
from lapclip.models.phantom.phantom import PhantomError


def add_build_phantom_arguments(parser: argparse.ArgumentParser) -> None:
    """Add the build-phantom options to a parser (or a subcommand's parser)."""
    parser.add_argument("--seed", type=int, default=0, help="random seed (non-negative integer)")
    parser.add_argument("--kind", choices=KINDS, default="phantom",
                        help="phantom: 5 mm vessels and the RCM ring; synthetic: 2-4 mm vessels")
    parser.add_argument("--out", type=Path, required=True, help="output phantom directory")
    parser.add_argument("--clips", type=int, default=None,
                        help="number of already placed clips (0-6; default: random 0-5)")


def run_build_phantom(args: argparse.Namespace) -> int:
    """Build one phantom into args.out; print a one-line summary. Returns the exit status."""
    t0 = time.perf_counter()
    try:
        phantom = build_phantom(args.seed, args.kind, args.out, n_clips=args.clips)
    except (PhantomError, MeshError) as e:
        print(f"error: {e}", file=sys.stderr)
        return 1
    lengths = ", ".join(f"{n} {v.length * 1e3:.0f} mm (d {2e3 * v.radius:.1f} mm)"
                        for n, v in phantom.vessels.items())
    n_meshes = sum(len(m) for m in phantom.meshes.values())
    print(f"wrote {args.out / 'phantom.json'}: {phantom.kind} seed {phantom.seed}, {n_meshes} meshes, "
          f"{lengths}, {len(phantom.clips)} clips, {time.perf_counter() - t0:.2f} s")
    return 0


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="python -m lapclip.models.phantom",
                                     description="Write a procedural phantom directory (phantom.json + OBJ).")
    add_build_phantom_arguments(parser)
    return run_build_phantom(parser.parse_args(argv))
