"""`lapclip calibrate PAIRS.csv`: the camera pose X_WC from point pairs (see
lapclip.systems.pointcloud.calibration), printed as the scenario snippet that uses it."""

from __future__ import annotations

import argparse
import json
import os
from pathlib import Path

from lapclip.diagrams.cli.errors import UserError, user_errors


def add_calibrate_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("pairs", help="CSV of point pairs: x_C,y_C,z_C,x_W,y_W,z_W (metres)")
    parser.add_argument("--json", default=None, help="also write the pose, residuals and snippet here")
    parser.add_argument("--max-rms-mm", type=float, default=1.0,
                        help="exit 1 when the RMS residual exceeds this (default 1 mm: the clip budget)")


@user_errors("calibrate", ValueError, OSError)
def run_calibrate(args) -> int:
    import math

    from lapclip.systems.pointcloud.calibration import fit_camera_pose, read_pairs

    if not (math.isfinite(args.max_rms_mm) and args.max_rms_mm > 0):
        raise UserError(f"--max-rms-mm must be a positive number of millimetres, got {args.max_rms_mm}")
    if args.json:
        from lapclip.diagrams.cli.outputs import refuse_unwritable_file

        refuse_unwritable_file(args.json, "--json")
    cal = fit_camera_pose(*read_pairs(args.pairs))
    print(f"{len(cal.residuals_m)} pairs: RMS residual {cal.rms_mm:.3f} mm, max {cal.max_mm:.3f} mm "
          f"(pair {int(cal.residuals_m.argmax()) + 1})")
    print("# scenario snippet:")
    print(cal.camera_config_yaml(), end="")
    if cal.rms_mm > args.max_rms_mm:  # refused: nothing is written
        raise UserError(f"RMS residual {cal.rms_mm:.3f} mm > {args.max_rms_mm} mm; check the pairs (the largest "
                        "residual is listed above); nothing written")
    if args.json:
        out = Path(args.json)
        out.parent.mkdir(parents=True, exist_ok=True)
        tmp = out.with_name(out.name + ".tmp")
        tmp.write_text(json.dumps({**cal.to_json(), "scenario_yaml": cal.camera_config_yaml()}, indent=1))
        os.replace(tmp, out)
    return 0
