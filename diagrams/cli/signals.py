"""Ctrl-C and SIGTERM for `simulate` and `run`, from the first instant.

``main()`` (diagrams/cli/__init__.py) installs ``INTERRUPTS`` before the command's module is even
imported, in the holding mode: a signal that arrives while the command sets itself up (imports, the
scenario, the checks of --out) is remembered, not acted on, so the set-up is never cut half-way. The
command calls ``arm()`` once its --out is ready: a remembered signal then raises KeyboardInterrupt at once,
and from then on every signal does, as Ctrl-C always does; the command catches it and writes its report
(status ``interrupted``). ``pending()`` lets a wait (the robot's first status) end early.
"""

from __future__ import annotations

import signal
import threading


class Interrupts:
    """SIGINT / SIGTERM -> KeyboardInterrupt, held back until ``arm()`` (module docstring)."""

    def __init__(self):
        self.received: str | None = None
        self.holding = False
        self.installed = False

    def install(self, hold: bool = True) -> None:
        if threading.current_thread() is not threading.main_thread():
            return
        self.received, self.holding, self.installed = None, hold, True
        self._previous = (signal.signal(signal.SIGINT, self._on_signal),
                          signal.signal(signal.SIGTERM, self._on_signal))

    def _on_signal(self, signum, frame):
        self.received = signal.Signals(signum).name
        if not self.holding:
            raise KeyboardInterrupt(self.received)

    def pending(self) -> bool:
        return self.received is not None

    def arm(self) -> None:
        """From now on a signal raises KeyboardInterrupt; one that came before raises it now."""
        self.holding = False
        if self.received is not None:
            raise KeyboardInterrupt(self.received)

    def uninstall(self) -> None:
        if self.installed and threading.current_thread() is threading.main_thread():
            signal.signal(signal.SIGINT, self._previous[0])
            signal.signal(signal.SIGTERM, self._previous[1])
        self.installed = False
        self.holding = False


INTERRUPTS = Interrupts()
