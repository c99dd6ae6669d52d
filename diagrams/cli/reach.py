"""``lapclip reach``: which typical clip targets plan through the trocar (diagrams/experiments/bench_rcm.py)."""

from __future__ import annotations

from lapclip.diagrams.cli.errors import UserError, user_errors
from lapclip.diagrams.cli.exitcodes import EXIT_COMPLETED_WITH_FAILURES, EXIT_OK
from lapclip.diagrams.experiments.bench_rcm import reachability_report


def add_reach_arguments(parser) -> None:
    """Arguments of ``lapclip reach``: plans the typical clip targets of the Sim bench from Q_HOME."""
    parser.add_argument("--json", metavar="OUT", default=None, help="also write the table as JSON")


@user_errors("reach")
def run_reach(args) -> int:
    """``lapclip reach``: prints which typical targets are reachable through the trocar; exit 0 when
    at least one per jaw orientation is, else 3 (a check beyond its thresholds)."""
    import json

    rows = reachability_report()
    for r in rows:
        mark = "ok  " if r["ok"] else "FAIL"
        off = r["spin_offset_deg"]
        spin = f"  jaws {off:.1f} deg off the vessel" if off is not None and off >= 0.05 else ""
        print(f"{mark} {r['name']:<36} {r['plan_ms']:6.1f} ms  {r['duration_s']:5.2f} s{spin}  {r['reason']}")
    if args.json:
        try:
            with open(args.json, "w") as f:
                json.dump(rows, f, indent=1)
        except OSError as exc:
            raise UserError(f"cannot write {args.json}: {exc.strerror}") from None
    reached = all(any(r["ok"] for r in rows if r["name"].endswith(a)) for a in ("x", "y"))
    return EXIT_OK if reached else EXIT_COMPLETED_WITH_FAILURES
