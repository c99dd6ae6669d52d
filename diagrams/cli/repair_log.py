"""``lapclip repair-log LOG.mcap [--out FIXED.mcap]``: an interrupted run's log made complete and indexed.

A run killed by SIGKILL (or a power cut) leaves an MCAP file without its summary: Foxglove and the
indexed readers refuse it, streaming readers read it. This rewrites every complete message into a
complete file (in place by default, atomically).
A file that is not MCAP is refused; a complete log is left as it is.
"""

from __future__ import annotations

import argparse

from lapclip.diagrams.cli.errors import user_errors


def add_repair_log_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("log", help="the MCAP log to repair")
    parser.add_argument("--out", default=None, help="write the repaired log here (default: replace LOG)")


@user_errors("repair-log", FileNotFoundError, ValueError)
def run_repair_log(args: argparse.Namespace) -> int:
    from pathlib import Path

    from lapclip.diagrams.cli.errors import UserError
    from lapclip.diagrams.cli.outputs import refuse_unwritable_file
    from lapclip.systems.logger.mcap_log import repair_log

    if args.out is not None and Path(args.out).resolve() != Path(args.log).resolve():
        if Path(args.out).exists():
            raise UserError(f"--out {args.out} already exists: choose another file (nothing is overwritten)")
        refuse_unwritable_file(args.out, "--out")
    info = repair_log(args.log, args.out)
    if info["complete"]:
        print(f"{args.log} is complete and indexed: left as it is" + (f", copied to {args.out}" if args.out else ""))
        return 0
    note = f" (the original ended early: {info['error']})" if info["truncated"] else " (it was complete)"
    print(f"{info['messages']} messages on {info['channels']} channels -> {args.out or args.log}{note}")
    return 0
