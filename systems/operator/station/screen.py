"""What the operator's page shows, from the gate's state and the question asked (pure functions, no I/O).

The state word the page shows in large type (``display_state``), the clip list with each clip's result
(``clip_rows``), the current clip as "n of N" (``clip_position``), and the text of each question the gate asks
(``target_text``, ``plan_text``) with the buttons that apply to it (``QUESTION_ACTIONS``; every other button is
disabled). docs/architecture.md, "The operator's station".
"""

from __future__ import annotations

import math

import numpy as np

from lapclip.systems.rcm.cloud_clearance import clearance_text

NAMES = {"cystic_duct": "duct", "cystic_artery": "artery"}

# The gate's modes (gate_core.py) -> (key, the word on the screen). "stopped" is the STOP path's mode.
_MODES = {
    "capture": ("waiting", "waiting for capture"),
    "wait_localization": ("waiting", "waiting for capture"),
    "review_target": ("target_review", "target review"),
    "planning": ("planning", "planning"),
    "planning_retract": ("planning", "planning"),
    "final_check": ("planning", "planning"),
    "review_plan": ("plan_review", "plan review"),
    "retract_review": ("plan_review", "plan review"),
    "execute": ("moving", "MOVING"),
    "retract": ("moving", "MOVING"),
    "close": ("at_target", "at target"),
    "stopped": ("stopped", "STOPPED"),
}
_OUTCOMES = {"completed": ("done", "done"), "aborted": ("aborted", "aborted"), "fault": ("fault", "fault")}

# The clicks a page can send, and which questions they answer. "adjust" carries shift_mm, "approve_plan"
# the plan id on the screen.
ACTIONS = ("approve_target", "adjust", "reacquire", "swap", "skip", "abort", "approve_plan", "close", "decline",
           "retract")
QUESTION_ACTIONS = {
    "target": ("approve_target", "adjust", "reacquire", "swap", "skip", "abort"),
    "target_missing": ("reacquire", "swap", "skip", "abort"),
    "plan": ("approve_plan", "reacquire", "skip", "abort"),
    "plan_failed": ("reacquire", "skip", "abort"),
    # A retraction backs the jaws out of the body: only approve or end (skipping would leave them at the vessel).
    "retract_plan": ("approve_plan", "abort"),
    "retract_failed": ("abort",),
    "close": ("close", "decline", "abort"),
    "after_stop": ("retract", "abort"),
}
# What each click asks for, for the refusal "click ignored: no <what> under review".
ACTION_NEEDS = {
    "approve_target": "no target under review", "adjust": "no target under review", "swap": "no target under review",
    "approve_plan": "no plan under review", "close": "the jaws are not at a target",
    "decline": "the jaws are not at a target", "retract": "the arm is not stopped",
    "reacquire": "nothing to re-acquire for now", "skip": "nothing to skip now", "abort": "nothing to abort now",
}
# The largest adjustment one click may ask for, mm (the page's buttons send 1 and 5).
MAX_ADJUST_MM = 10.0


def clip_name(vessel: str, index: int) -> str:
    return f"{NAMES.get(vessel, vessel)} {int(index)}"


def display_state(mode: str | None, outcome: str = "", stopped: bool = False) -> tuple[str, str]:
    """(key, word) for the page's state line: "waiting for capture", "target review", ..., "STOPPED".

    ``stopped``: the STOP switch is pressed (shown at once, before the gate's next step takes it in)."""
    if mode == "done":
        return _OUTCOMES.get(outcome, ("done", "done"))
    if stopped:
        return "stopped", "STOPPED"
    return _MODES.get(mode or "capture", ("waiting", mode or "waiting for capture"))


def clip_position(order, clip) -> tuple[int, int] | None:
    """(n, N): the clip's place in the run's order, from 1, and the number of clips; None without a clip."""
    order = [tuple(c) for c in order]
    if clip is None or tuple(clip) not in order:
        return None
    return order.index(tuple(clip)) + 1, len(order)


def clip_rows(order, records, current=None) -> list[dict]:
    """One row per clip of ``order``: its name and result ("to do", "in progress", "closed", "skipped", ...)."""
    by_clip = {(r.vessel, int(r.index)): r for r in records}
    rows = []
    for vessel, index in order:
        r = by_clip.get((vessel, int(index)))
        result = "to do" if r is None else r.status
        if result == "pending":
            result = "in progress" if current is not None and tuple(current) == (vessel, int(index)) else "not finished"
        rows.append({"clip": f"{vessel}:{int(index)}", "name": clip_name(vessel, index), "result": result,
                     "reason": "" if r is None else r.reason,
                     "current": current is not None and tuple(current) == (vessel, int(index))})
    return rows


def target_text(target) -> str:
    """"duct 0: target at (612.3, -4.1, 38.0) mm, 50 % along the vessel" (or "no spline")."""
    who = clip_name(target.vessel, target.index)
    p = np.asarray(target.p_W, float)
    if not target.found or not np.all(np.isfinite(p)):
        return f"{who}: NO SPLINE: re-acquire, swap duct/artery, skip or abort"
    p = p * 1e3
    text = f"{who}: target at ({p[0]:.1f}, {p[1]:.1f}, {p[2]:.1f}) mm"
    if math.isfinite(target.fraction):
        text += f", {target.fraction * 100:.0f} % along the vessel"
    return text + (f" [{'; '.join(target.flags)}]" if target.flags else "")


def plan_text(plan) -> str:
    """"motion clip-3: 4.2 s, max RCM error 0.12 mm, min shaft clearance 6.1 mm ..." (or why it failed)."""
    verb = "retraction" if is_retraction(plan) else "motion"
    if not plan.ok:
        return f"{verb} {plan.plan_id} FAILED verification: {plan.reason}"
    v = plan.verification or {}
    rcm = v.get("max_rcm_error_m", math.nan)
    parts = [f"{plan.duration_s:.1f} s"] + ([f"max RCM error {rcm * 1e3:.2f} mm"] if math.isfinite(rcm) else [])
    clear = clearance_text(v)
    if clear:
        parts.append(clear)
    if "final_check" in v:
        parts.append(f"last-millimetre check: {v['final_check']}")
    return f"{verb} {plan.plan_id}: " + ", ".join(parts)


def is_retraction(plan) -> bool:
    return str(plan.plan_id).startswith("retract") or "retract" in tuple(str(p) for p in plan.phase[:1])
