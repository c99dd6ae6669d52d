"""The operator gate's steps: what each mode does with its inputs, on a working copy of the GateState.

gate_core.step dispatches on the mode to these functions (docs/architecture.md, "The diagram"); each reads
and changes a :class:`Draft` (the state being made), logs its events and may return a :class:`PlanRequest`.
They are pure (no Drake Context, no clock): the gate's core and its tests call them through ``step``;
``inputs`` is always a gate_core.GateInputs.
"""

from __future__ import annotations

import dataclasses
import functools
import math
from dataclasses import dataclass

import numpy as np
from pydrake.math import RigidTransform

from lapclip.systems.types import (
    ClipRecord,
    ClipTarget,
    ControllerStatus,
    GateEvent,
    Localization,
    Plan,
    _Immutable,
    swap_localization,
)

# Closing waits until every joint moves slower than this (rad/s), at least SETTLE_MIN_S after the motion
# ended and at most SETTLE_TIMEOUT_S.
SETTLED_JOINT_SPEED = 5e-4
SETTLE_MIN_S = 0.3
SETTLE_TIMEOUT_S = 2.0
# How long the gate waits on a measured state that is not finite, where it needs one, before a fault (s).
STATE_TIMEOUT_S = 1.0

# Gate modes.
CAPTURE, WAIT_LOCALIZATION, REVIEW_TARGET, PLANNING, REVIEW_PLAN, EXECUTE, CLOSE = (
    "capture", "wait_localization", "review_target", "planning", "review_plan", "execute", "close")
PLANNING_RETRACT, RETRACT_REVIEW, RETRACT, DONE = "planning_retract", "retract_review", "retract", "done"
CHECK = "final_check"  # at the align waypoint, the last-millimetre check (systems/calibration/check.py)
STOPPED = "stopped"  # STOP pressed: the arm holds; the operator answers after_stop (retract or end)
# Modes in which the jaws may be in the tissue at the clip: after a STOP there, "retract" backs them out.
MOTION_MODES = (EXECUTE, CHECK, CLOSE, PLANNING_RETRACT, RETRACT_REVIEW, RETRACT)


@dataclass(frozen=True)
class PlanRequest(_Immutable):
    """A motion the gate needs planned.

    Attributes:
        request_id: counts the gate's requests from 1 (a result answers exactly one id).
        kind: "clip" (approach, align, insert to ``X_WT``) or "retract" (back out along the shaft).
        q: (7,) measured joint positions the motion starts from, rad.
        vessel, index: the clip it serves.
        X_WT: the approved clip pose (clip requests; None for retractions).
        cloud: the capture (types.Cloud) the target was localized in, which the plan's shaft clearance is
            verified against (None: none matched the localization).
    """

    request_id: int
    kind: str
    q: np.ndarray
    vessel: str
    index: int
    X_WT: RigidTransform | None = None
    cloud: object = None


@dataclass(frozen=True)
class PlanResult(_Immutable):
    """The answer to a PlanRequest: the plan (verified or not), or why planning raised."""

    request_id: int
    plan: Plan | None = None
    error: str = ""


@functools.cache
def field_names(cls) -> tuple[str, ...]:
    """The field names of a dataclass (dataclasses.fields walks the class's fields at every call)."""
    return tuple(f.name for f in dataclasses.fields(cls))


def same_value(a, b) -> bool:
    """Whether two state values are the same: objects by identity (the states' values are immutable),
    tuples element by element, numbers and strings by value (NaN equals NaN)."""
    if a is b:
        return True
    if isinstance(a, tuple) and isinstance(b, tuple):
        return len(a) == len(b) and all(x is y for x, y in zip(a, b))
    if isinstance(a, float) and isinstance(b, float):
        return a == b or (a != a and b != b)
    return type(a) is type(b) and isinstance(a, (int, str, bool)) and a == b


class Draft:
    """A mutable working copy of a GateState for one step (the input state is never changed)."""

    def __init__(self, state, t: float):
        self._cls = type(state)
        self._state = state
        self.__dict__.update({name: getattr(state, name) for name in field_names(self._cls)})
        self.records = list(state.records)
        self.t = t
        self.new_events: list[GateEvent] = []
        self.by = None  # the client of the decision made in this step (copied into its events)
        self.release_stop = False  # the operator chose after a STOP: the shell releases the switch

    def freeze(self):
        """The new state; the input state itself where no value changed (a step that only waited)."""
        values = {name: getattr(self, name) for name in field_names(self._cls)}
        values.update(records=tuple(self.records), events=self.events + tuple(self.new_events))
        old = self._state
        if not self.new_events and all(same_value(v, getattr(old, k)) for k, v in values.items()):
            return old
        return self._cls(**values)

    def event(self, kind: str, **fields) -> None:
        where = dict(vessel=self.clip[0], index=int(self.clip[1])) if self.clip else {}
        if self.by and "by" not in fields:
            fields["by"] = self.by
        self.new_events.append(GateEvent(t=float(self.t), type=kind, **where, **fields))

    def record(self) -> ClipRecord:
        for r in self.records:
            if (r.vessel, r.index) == tuple(self.clip):
                return r
        r = ClipRecord(vessel=self.clip[0], index=int(self.clip[1]))
        self.records.append(r)
        return r

    def update_record(self, **changes) -> None:
        old = self.record()
        self.records[self.records.index(old)] = old.replace(**changes)

    def finish(self, reason: str = "", outcome: str = "completed") -> None:
        self.mode, self.approved, self.pending, self.reason, self.outcome = DONE, None, None, reason, outcome
        self.event("done", reason=reason, outcome=outcome)

    def fault(self, why: str) -> None:
        self.approved = None
        self.event("fault", reason=why)
        self.finish(why, "fault")


def state_ready(s: Draft, inputs) -> bool:
    """True when the measured state is 7 + 7 finite numbers; else hold (and fault after STATE_TIMEOUT_S)."""
    q, v = np.asarray(inputs.q, float), np.asarray(inputs.v, float)
    if q.shape == (7,) and v.shape == (7,) and np.all(np.isfinite(q)) and np.all(np.isfinite(v)):
        if not math.isnan(s.state_invalid_since):
            s.state_invalid_since, s.reason = math.nan, ""
        return True
    if math.isnan(s.state_invalid_since):
        s.state_invalid_since = inputs.t
    if inputs.t - s.state_invalid_since >= STATE_TIMEOUT_S - 1e-9:
        raise RuntimeError(f"the measured arm state has not been 14 finite numbers for {STATE_TIMEOUT_S:.1f} s")
    s.reason = "waiting for a finite measured arm state"
    return False


def clearance_fields(plan: Plan) -> dict:
    """The shaft clearance a plan was verified with, and the simulator's check beside it (m), as event fields."""
    v = plan.verification or {}
    return {k: float(v[name]) for k, name in (("clearance_m", "min_clearance_m"),
                                              ("check_clearance_m", "check_clearance_m"))
            if name in v and np.isfinite(v[name])}


def capture_of(inputs):
    """The capture the localization came from (inputs.cloud when their capture ids match), else None."""
    cloud = inputs.cloud
    return cloud if cloud is not None and getattr(cloud, "capture_id", None) == inputs.localization.capture_id else None


def request_plan(s: Draft, kind: str, q, X_WT=None, cloud=None) -> PlanRequest:
    s.requests += 1
    s.pending = PlanRequest(request_id=s.requests, kind=kind, q=np.array(q, float), vessel=s.clip[0],
                            index=int(s.clip[1]), X_WT=X_WT, cloud=cloud)
    s.mode = PLANNING if kind == "clip" else PLANNING_RETRACT
    return s.pending


def request_capture(s: Draft) -> None:
    s.capture_request += 1
    s.awaiting_capture, s.check = s.capture_request, ""
    s.mode = WAIT_LOCALIZATION
    s.event("capture", capture_request=s.capture_request)


def next_clip(s: Draft, operator, loc) -> None:
    s.stop_by = s.stopped_from = s.stop_where = ""  # a STOP before is over
    s.clip = operator.choose_next(list(s.remaining), loc)
    if s.clip is None:
        s.finish("all clips done" if not s.remaining else "operator finished")
        return
    s.clip = (s.clip[0], int(s.clip[1]))
    s.remaining = tuple(c for c in s.remaining if c != s.clip)
    s.record()
    s.event("next_clip")
    request_capture(s)


def target_of(loc: Localization, clip) -> ClipTarget:
    for target in loc.targets:
        if (target.vessel, target.index) == tuple(clip):
            return target
    return ClipTarget(vessel=clip[0], index=int(clip[1]), fraction=float("nan"))


def review_target(s: Draft, inputs, operator, adjust_fn, loc) -> PlanRequest | None:
    d = operator.review_target(s.target, loc)
    if d is None:  # an interactive operator has not answered yet: hold and ask again
        return None
    s.by = d.by or None
    s.event("review_target", action=d.action, shift_m=d.shift_m, note=d.note, found=bool(s.target.found))
    if d.action == "swap":
        s.identity_swapped = not s.identity_swapped
        s.target = target_of(swap_localization(loc), s.clip)
        s.event("swap_identity", swapped=s.identity_swapped)
        return None  # Review the target of the other vessel's spline.
    if d.action == "adjust":
        if adjust_fn is None:
            raise RuntimeError("the operator adjusted a target but the gate has no adjust function")
        s.target = adjust_fn(s.target, loc, d.shift_m)
        return None  # Review the adjusted target again.
    if d.action != "approve":
        handle_non_approval(s, d)
        return None
    X_WT = (s.target.X_WT if s.tool_check is None
            else s.tool_check.before_planning(s.target, inputs.tool, s.awaiting_capture, s.event))
    s.check_cloud = capture_of(inputs)
    return request_plan(s, "clip", inputs.q, X_WT, s.check_cloud)


def review_plan(s: Draft, operator, loc) -> None:
    d = operator.review_plan(s.plan)
    if d is None:  # an interactive operator has not answered yet: hold and ask again
        return
    s.by = d.by or None
    s.event(f"review_{'retract' if s.mode == RETRACT_REVIEW else 'plan'}", action=d.action,
            plan_id=s.plan.plan_id, approved_id=d.plan_id, note=d.note, plan_ok=bool(s.plan.ok))
    if d.action == "approve" and d.plan_id == s.plan.plan_id and s.plan.ok:
        s.approved = (s.tool_check.waypoint_plan(s.plan) if s.mode == REVIEW_PLAN and not s.check and s.tool_check
                      else None) or s.plan  # with the last-millimetre check: to the waypoint first
        s.check = "waypoint" if s.approved is not s.plan else s.check
        s.update_record(plan_ids=s.record().plan_ids + tuple(dict.fromkeys((s.plan.plan_id, s.approved.plan_id))))
        s.event("approve", plan_id=s.approved.plan_id)
        s.mode = EXECUTE if s.mode == REVIEW_PLAN else RETRACT
    elif d.action == "approve":
        s.reason = (f"approval of '{d.plan_id}' does not match plan '{s.plan.plan_id}'" if d.plan_id != s.plan.plan_id
                    else f"plan '{s.plan.plan_id}' failed verification and cannot be approved: {s.plan.reason}")
        s.event("approval_mismatch", reason=s.reason)
    else:
        handle_non_approval(s, d)


def handle_non_approval(s: Draft, d) -> None:
    s.approved = None
    if d.action == "reacquire":
        s.update_record(reacquisitions=s.record().reacquisitions + 1)
        request_capture(s)
    elif d.action == "skip":
        if s.record().status == "pending":
            s.update_record(status="skipped", reason=d.note)
        s.mode = CAPTURE
    elif d.action == "abort":
        if s.record().status == "pending":
            s.update_record(status="aborted", reason=d.note or "operator aborted")
        s.finish("operator aborted", "aborted")


def watch_execution(s: Draft, t: float, ctrl: ControllerStatus | None, timeout_s: float) -> None:
    plan = s.approved
    if ctrl is not None and ctrl.done_plan_id == plan.plan_id:
        s.approved = None
        s.event("executed", plan_id=plan.plan_id)
        s.mode = CLOSE if s.mode == EXECUTE else CAPTURE
        if s.mode == CAPTURE:  # retracted: a STOP before it is over
            s.stop_by = s.stopped_from = s.stop_where = ""
        if s.mode == CLOSE and s.check == "waypoint":  # at the waypoint: a capture for the last-millimetre check
            request_capture(s)
            s.mode, s.check = CHECK, "measure"
    elif ctrl is not None and ctrl.holding and ctrl.plan_id == plan.plan_id:
        fail_clip(s, f"controller holds: {ctrl.reason or ctrl.mode}")
    elif t - s.mode_since > plan.duration_s + timeout_s:
        fail_clip(s, "execution timed out")


def fail_clip(s: Draft, reason: str) -> None:
    s.update_record(status="failed", reason=reason)
    s.approved = None
    s.event("clip_failed", reason=reason)
    s.finish(reason, "fault")


def close_clip(s: Draft, inputs, operator) -> PlanRequest | None:
    if not state_ready(s, inputs):
        return None
    t = inputs.t
    # Close only once the arm has come to rest at the target (the motion's last millimetres lag the
    # command by the joint controller's tracking delay), or after SETTLE_TIMEOUT_S.
    settled = float(np.max(np.abs(inputs.v))) < SETTLED_JOINT_SPEED and t - s.mode_since >= SETTLE_MIN_S
    if not settled and t - s.mode_since < SETTLE_TIMEOUT_S:
        return None
    close = operator.close_clip(s.target)
    if close is None:  # not answered yet
        return None
    # Who answered: a Decision says so; a plain yes / no comes from the operator's page (its last click's
    # client) or the operator itself.
    s.by = getattr(operator, "decided_by", None) or getattr(operator, "by", None) or None
    if hasattr(close, "action"):  # a Decision: "abort" ends here (the jaws stay, holding); anything else declines
        s.by = close.by or s.by
        if close.action == "abort":
            s.event("close_declined", action="abort", note=close.note)
            handle_non_approval(s, close)
            return None
        close = False
    if close:
        s.update_record(status="closed", t_close_s=float(t), q_close=np.array(inputs.q, float), target=s.target,
                        plan_id=s.plan.plan_id, X_WT_planned=s.plan.X_WT_target)
        s.event("close", plan_id=s.plan.plan_id)
    else:
        s.update_record(status="skipped")
        s.event("close_declined")
    # After the last-millimetre check the newest capture shows the tool at the waypoint: verify against the clip's.
    return request_plan(s, "retract", inputs.q, cloud=s.check_cloud if s.check else capture_of(inputs))


# ---- STOP (docs/architecture.md, "The operator's station") ---------------------------------------------

def jaws_where(s: Draft, t: float) -> str:
    """Where the jaws are, in words, for the status line and the clip's record after a STOP."""
    if not s.clip:
        return "jaws clear of the vessels"
    clip = f"{s.clip[0]} clip {s.clip[1]}"
    if s.mode == EXECUTE and s.approved is not None:
        d = float(s.approved.duration_s)
        frac = min(1.0, max(0.0, (t - s.mode_since) / d)) if d > 0 else 1.0
        return f"jaws on the way to {clip} ({frac:.0%} of the motion)"
    if s.mode == CHECK:
        return f"jaws at the align waypoint of {clip}"
    if s.mode == RETRACT:
        return f"jaws backing out from {clip}"
    if s.mode in MOTION_MODES:
        return f"jaws at {clip}"
    return f"jaws clear of the vessels (before {clip})"


def stop(s: Draft, by: str) -> None:
    """STOP pressed: withdraw the plan (the controller already holds), drop a pending plan request, say where
    the jaws are (event "stopped", the clip's record) and wait for the operator's after_stop."""
    interrupted = s.approved.plan_id if s.approved is not None else None
    s.stop_where = jaws_where(s, s.t)
    s.stopped_from, s.stop_by = s.mode, by
    s.approved = s.pending = None
    s.mode, s.reason = STOPPED, f"stopped by {by}"
    s.event("stopped", by=by, plan_id=interrupted, note=s.stop_where, reason=f"STOP in mode {s.stopped_from}")
    if s.clip:
        s.update_record(reason=f"stopped by {by}: {s.stop_where}")


def stopped_text(s: Draft | object) -> str:
    """The status line while stopped: "STOPPED, holding, jaws at <vessel> clip <i>" and what may come next."""
    action = ("retract along the approach (then its plan review) or end" if s.stopped_from in MOTION_MODES
              else "resume (a new capture of this clip) or end")
    return f"STOPPED, holding, {s.stop_where} ({s.reason}): {action}"


def after_stop(s: Draft, inputs, operator) -> PlanRequest | None:
    """Mode STOPPED: asks ``operator.after_stop(text)``; "retract" releases the switch and plans a retraction
    along the approach (reviewed like any retraction; with the jaws clear of the vessels the clip starts
    again from a new capture), "abort" ends ("aborted", "stopped by <by>"); None: hold and ask again."""
    ask = getattr(operator, "after_stop", None)
    if ask is None:
        from lapclip.systems.operator.decision import Decision

        d = Decision("abort", note="this operator cannot answer after a STOP")
    else:
        d = ask(stopped_text(s))
    if d is None or (d.action == "retract" and not state_ready(s, inputs)):
        return None
    s.by = d.by or None
    if d.action not in ("retract", "abort"):
        s.event("after_stop", action=d.action, note=d.note, reason="not an answer after STOP: retract or end")
        return None
    s.event("after_stop", action=d.action, note=d.note)
    pending = bool(s.clip) and s.record().status == "pending"
    if d.action == "abort":
        if pending:
            s.update_record(status="aborted")
        s.finish(f"stopped by {s.stop_by}", "aborted")
        return None
    s.release_stop, s.reason = True, ""
    if s.stopped_from not in MOTION_MODES:  # nothing to back out of: this clip again, from a new capture
        if s.clip and pending:
            s.remaining = (tuple(s.clip),) + tuple(c for c in s.remaining if c != tuple(s.clip))
            s.update_record(reason="")
        s.stop_by = s.stopped_from = s.stop_where = ""
        s.clip, s.mode = None, CAPTURE
        return None
    if pending:
        s.update_record(status="stopped")
    cloud = s.check_cloud if s.check_cloud is not None else capture_of(inputs)
    s.check = ""
    return request_plan(s, "retract", inputs.q, cloud=cloud)
