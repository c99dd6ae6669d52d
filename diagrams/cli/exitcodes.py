"""One exit-code convention for every `lapclip` command (README "Exit codes").

0  done: the command did what was asked (a procedure: completed, every clip succeeded).
1  the user's mistake: bad input or arguments, a refused request (non-empty --out, mixed datasets,
   a calibration above its RMS limit); nothing was changed.
2  a procedure ended without completing: fault, operator abort, interrupt (Ctrl-C / SIGTERM), timeout.
3  completed, with failures: a procedure completed but some clips failed or were skipped; a check
   command (replay, reach) found results beyond its thresholds.
"""

EXIT_OK = 0
EXIT_USER_ERROR = 1
EXIT_NOT_COMPLETED = 2
EXIT_COMPLETED_WITH_FAILURES = 3


def procedure_exit_code(status: str, success_count: int, clip_count: int) -> int:
    """The exit code of a procedure report (docs/architecture.md report: status, success_count, clip_count)."""
    if status != "completed":
        return EXIT_NOT_COMPLETED
    if clip_count == 0 or success_count < clip_count:
        return EXIT_COMPLETED_WITH_FAILURES
    return EXIT_OK
