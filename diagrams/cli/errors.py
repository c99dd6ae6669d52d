"""The one error path of every `lapclip` command: a user mistake is one line on stderr and exit code 1.

A command raises ``UserError`` (or lets a ValueError / OSError of the code it calls rise) and
``user_errors`` turns it into ``lapclip COMMAND: error: <first line>``, exit code 1
(``exitcodes.EXIT_USER_ERROR``). ``main()`` (diagrams/cli/__init__.py) does the same for anything else
that escapes a command. Set ``LAPCLIP_DEBUG=1`` to see the traceback instead.
"""

from __future__ import annotations

import functools
import os
import sys

from lapclip.diagrams.cli.exitcodes import EXIT_USER_ERROR


class UserError(Exception):
    """A user mistake the command itself found (bad argument, missing file, refused request)."""


def report(command: str | None, error: BaseException) -> int:
    """Print the error as one line (``lapclip COMMAND: error: ...``) and return EXIT_USER_ERROR."""
    text = str(error).strip().splitlines()
    where = f"lapclip {command}" if command else "lapclip"
    print(f"{where}: error: {text[0] if text else type(error).__name__}", file=sys.stderr)
    return EXIT_USER_ERROR


def user_errors(command: str, *errors: type[BaseException]):
    """Decorate ``run_<command>(args)``: UserError and the given exception types become ``report``."""
    caught = (UserError, *errors)

    def decorate(run):
        @functools.wraps(run)
        def wrapper(*args, **kwargs):
            try:
                return run(*args, **kwargs)
            except caught as e:
                if os.environ.get("LAPCLIP_DEBUG"):
                    raise
                return report(command, e)
        return wrapper
    return decorate
