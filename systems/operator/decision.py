"""What an operator answers at the gate, and the order clips go on in (docs/architecture.md, "The diagram").

Shared by every operator (operators.py: scripted and terminal; meshcat_ui.py: the Meshcat page), so that
none of them imports another.
"""

from __future__ import annotations

from dataclasses import dataclass, field

from lapclip.systems.operator.config import OperatorConfig
from lapclip.systems.types import TARGETS_PER_VESSEL, VESSELS

ACTIONS = ("approve", "adjust", "reacquire", "skip", "abort", "swap", "retract")


@dataclass(frozen=True)
class Decision:
    """An operator's answer.

    Attributes:
        action: one of ACTIONS.
        plan_id: for "approve" of a plan: the exact plan id approved.
        shift_m: for "adjust": signed move of the target along its spline, m.
        note: free text for the log.
        by: the client that made it ("scripted", "terminal", "meshcat", "page:<n>@<address>"); the gate
            copies it into every event it logs for this decision.

    "retract" answers only ``after_stop`` (the arm held by STOP backs out along the approach, after its
    plan review); "abort" ends the procedure at any question.
    """

    action: str
    plan_id: str = ""
    shift_m: float = 0.0
    note: str = ""
    by: str = field(default="", compare=False)  # who answered, not what: equal decisions compare equal

    def __post_init__(self):
        if self.action not in ACTIONS:
            raise ValueError(f"unknown operator action '{self.action}' (one of {', '.join(ACTIONS)})")


def default_order() -> list[tuple[str, int]]:
    """The paper's order: the duct's three clips from the gallbladder side, then the artery's."""
    return [(v, i) for v in VESSELS for i in range(TARGETS_PER_VESSEL)]


def parse_order(order: list[str]) -> list[tuple[str, int]]:
    """["cystic_duct:0", ...] -> [("cystic_duct", 0), ...]; raises ValueError on a bad entry."""
    result = []
    for entry in order:
        vessel, _, index = str(entry).partition(":")
        if vessel not in VESSELS or not index.isdigit() or int(index) >= TARGETS_PER_VESSEL:
            raise ValueError(f"bad clip '{entry}' in operator.order (use e.g. 'cystic_duct:0')")
        result.append((vessel, int(index)))
    return result


def clip_order(config: OperatorConfig) -> list[tuple[str, int]]:
    """The clips ``config`` asks for, in order: ``order`` (or the paper's), cut to ``max_clips`` when > 0."""
    order = parse_order(config.order) if config.order else default_order()
    return order[: config.max_clips] if config.max_clips > 0 else order


def next_in_order(order, remaining) -> tuple[str, int] | None:
    """The first clip of ``order`` still in ``remaining``, or None (the procedure is finished)."""
    for clip in order:
        if clip in remaining:
            return clip
    return None
