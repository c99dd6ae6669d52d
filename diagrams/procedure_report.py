"""The procedure's report (report.json, docs/architecture.md "Outputs") and its printed per-clip table."""

from __future__ import annotations

import math
import sys

import numpy as np

from lapclip.diagrams.calibration import clip_corrections_mm
from lapclip.systems.rcm.cloud_clearance import plan_clearances_mm
from lapclip.systems.types import ClipRecord, PlacedClip


def print_table(report: dict, stream=sys.stdout) -> None:
    print(f"{'vessel':<14} {'clip':>4} {'result':>8} {'lateral mm':>10} {'angle deg':>9} {'RCM max mm':>10} "
          f"{'re-acq':>6}  note", file=stream)
    for c in report["clips"]:
        lat = "-" if c["lateral_error_mm"] is None else f"{c['lateral_error_mm']:.3f}"
        ang = "-" if c["angle_error_deg"] is None else f"{c['angle_error_deg']:.1f}"
        rcm = "-" if c["rcm_max_error_mm"] is None else f"{c['rcm_max_error_mm']:.3f}"
        truth = report["ground_truth"]
        result = ("ok" if c["success"] else "FAIL") if truth else ("closed" if c["status"] == "closed" else "FAIL")
        print(f"{c['vessel']:<14} {c['index']:>4} {result:>8} {lat:>10} {ang:>9} "
              f"{rcm:>10} {c['reacquisitions']:>6}  {c['note']}", file=stream)
    counted = (f"clips succeeded: {report['success_count']} / {report['clip_count']}"
               if report["ground_truth"] else
               f"clips closed: {report['closed_count']} / {report['clip_count']} (no ground truth on this station)")
    print(f"{counted}   sim {report['sim_s']:.1f} s in {report['wall_s']:.1f} s wall", file=stream)


def _num(x, scale=1.0):
    return None if x is None or not np.isfinite(x) else float(x) * scale


def make_report(built, root, scenario, status, *, sim_s, wall_s) -> dict:
    """report.json (docs/architecture.md, "Outputs") from the gate's ClipRecords, the evaluator's
    PlacedClips (matched by vessel and index) and its per-plan RCM maxima (matched by the record's plan ids)."""
    gate_context = built.gate.GetMyContextFromRoot(root)
    placed: tuple[PlacedClip, ...] = ()
    rcm_max: dict[str, float] = {}
    if built.evaluator is not None:
        ev_context = built.evaluator.GetMyContextFromRoot(root)
        placed = built.evaluator.GetOutputPort("placed_clips").Eval(ev_context)
        rcm_max = built.evaluator.GetOutputPort("rcm_max").Eval(ev_context)
    clips = []
    record: ClipRecord
    for record in built.gate.records(gate_context):
        ev = next((c for c in placed if (c.vessel, c.index) == (record.vessel, record.index)), None)
        # Over every motion of this clip: its approach/insert plan and its retraction.
        rcm_values = [rcm_max[pid] for pid in record.plan_ids if pid in rcm_max]
        rcm = max(rcm_values) if rcm_values else None
        if record.reason:
            note = record.reason
        elif ev is not None:
            note = ev.reason or "clip placed"
        elif record.status == "closed":
            note = "clip closed (no ground truth on this station)"
        elif record.status == "pending":
            note = f"not finished: the procedure ended ({status})"
        else:
            note = record.status
        clips.append({
            "vessel": record.vessel, "index": int(record.index),
            "success": bool(ev is not None and ev.success),
            "lateral_error_mm": _num(ev.lateral_error_m, 1e3) if ev else None,
            "angle_error_deg": _num(math.degrees(ev.angle_error_rad)) if ev else None,
            "rcm_max_error_mm": _num(rcm, 1e3),
            "reacquisitions": int(record.reacquisitions),
            "target_error_mm": _num(ev.target_error_m, 1e3) if ev else None,
            "tip_error_mm": _num(ev.tip_error_m, 1e3) if ev else None,
            "tracking_error_mm": _num(ev.tracking_error_m, 1e3) if ev else None,
            **plan_clearances_mm(built.gate.GetOutputPort("events").Eval(gate_context), record.plan_ids),
            **clip_corrections_mm(built.gate.GetOutputPort("events").Eval(gate_context), record),
            "status": record.status,
            "note": note,
        })
    return {"clips": clips, "success_count": int(sum(c["success"] for c in clips)),
            "closed_count": int(sum(c["status"] == "closed" for c in clips)),
            "ground_truth": built.evaluator is not None, "clip_count": len(clips), "wall_s": float(wall_s),
            "sim_s": float(sim_s),
            "phantom_seed": None if scenario.phantom.directory else int(scenario.phantom.seed),
            "status": status}
