"""``lapclip import-real``: real camera recordings with hand-labelled targets as samples."""

from __future__ import annotations

import argparse
from pathlib import Path

import numpy as np
from pydrake.math import RigidTransform

from lapclip.diagrams.cli.errors import user_errors
from lapclip.diagrams.experiments.import_real import (
    REFERENCE_CROP_CENTRE,
    REFERENCE_CROP_SIZE,
    RealImportError,
    import_real,
)
from lapclip.systems.pointcloud.config import PreprocessConfig


def add_import_real_arguments(parser: argparse.ArgumentParser) -> None:
    """Arguments of ``lapclip import-real``."""
    parser.add_argument("--clouds", type=Path, required=True, help="folder of <name>.ply/.pcd clouds")
    parser.add_argument("--labels", type=Path, required=True,
                        help="folder of <name>_target1.ply (duct) / <name>_target2.ply (artery)")
    parser.add_argument("--out", type=Path, required=True, help="output folder")
    parser.add_argument("--units", choices=("auto", "m", "mm"), default="auto",
                        help="units of the files (default: auto-detect)")
    parser.add_argument("--tolerance", type=float, default=5e-4,
                        help="segment-to-cloud matching distance, m (default 0.0005)")
    parser.add_argument("--crop-centre", type=float, nargs=3, default=list(REFERENCE_CROP_CENTRE),
                        metavar=("X", "Y", "Z"), help="crop box centre in the camera frame, m")
    parser.add_argument("--crop-size", type=float, default=REFERENCE_CROP_SIZE,
                        help="crop box edge, m (default 0.6)")
    parser.add_argument("--X-WC", dest="X_WC", type=Path, default=None,
                        help="text file with the 4x4 camera pose in the robot base frame")


@user_errors("import-real", ValueError, OSError)
def run_import_real(args: argparse.Namespace) -> int:
    """Run ``lapclip import-real``; one-line error and exit status 2 on bad input."""
    c = np.asarray(args.crop_centre, float)
    config = PreprocessConfig(crop_frame="C", crop_min=list(c - args.crop_size / 2),
                              crop_max=list(c + args.crop_size / 2), plane_max_tilt_deg=90.0,
                              plane_height_min=0.0, plane_height_max=0.0)
    X_WC = None
    if args.X_WC is not None:
        try:
            X_WC = RigidTransform(np.loadtxt(args.X_WC).reshape(4, 4))
        except (OSError, ValueError) as e:
            raise RealImportError(f"{args.X_WC}: not a 4x4 pose matrix ({e})") from None
    m = import_real(args.clouds, args.labels, args.out, args.units, args.tolerance, config, X_WC)
    print(f"{m['count']} recordings imported -> {args.out}")
    return 0
