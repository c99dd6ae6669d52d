"""The software STOP: a latch any thread may press, read by the controller's ``hold`` input each control period.

The operator's page (or a terminal key, or a test) calls :meth:`StopSwitch.press` from its own thread; the
:class:`~lapclip.systems.operator.stop_source.StopSource` system (or anything else that polls) reads
:meth:`StopSwitch.pressed` at the controller's rate, so the arm holds within one control period whatever the
gate is doing. Only the gate releases it (:meth:`StopSwitch.release`), once the operator has chosen what comes
next (retract along the approach, after its plan review, or end). It is a software stop beside the robot's own
emergency stop, never instead of it (docs/architecture.md, "The operator's station").
"""

from __future__ import annotations

import threading
import time
from dataclasses import dataclass


@dataclass(frozen=True)
class StopPress:
    """One press: who pressed (a client name: "page:1", "terminal", ...) and when (seconds, wall clock)."""

    by: str
    wall_time_s: float


class StopSwitch:
    """A thread-safe STOP latch: pressed until released; presses while pressed are kept for the log."""

    def __init__(self):
        self._lock = threading.Lock()
        self._pressed: StopPress | None = None
        self._presses: list[StopPress] = []

    def press(self, by: str = "") -> None:
        """Latch the stop (idempotent while pressed). Safe from any thread."""
        with self._lock:
            p = StopPress(by=str(by), wall_time_s=time.time())
            self._presses.append(p)
            if self._pressed is None:
                self._pressed = p

    def pressed(self) -> bool:
        with self._lock:
            return self._pressed is not None

    def pressed_by(self) -> str:
        """The client of the press that latched the stop ("" when not pressed)."""
        with self._lock:
            return self._pressed.by if self._pressed is not None else ""

    def release(self, if_presses: int | None = None) -> bool:
        """Unlatch (the gate does this once the operator chose to retract). With ``if_presses``, only when
        no press came after the gate read the switch (``len(presses())`` was that): a press made while the
        gate decided is never lost. Returns whether it released."""
        with self._lock:
            if if_presses is not None and len(self._presses) != if_presses:
                return False
            self._pressed = None
            return True

    def presses(self) -> tuple[StopPress, ...]:
        with self._lock:
            return tuple(self._presses)
