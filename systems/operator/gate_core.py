"""The operator gate's logic as a pure function: ``step(state, inputs, operator) -> (state, outputs)``.

No Drake Context here: a :class:`GateState` (immutable), a :class:`GateInputs` (what the ports read) and
the operator object go in, the next state and a :class:`GateOutputs` come out; the OperatorGate LeafSystem
(gate.py) is the thin shell that reads ports, calls :func:`step` and writes state (docs/architecture.md,
"The diagram": heavy work in update events, outputs only read state, pure functions under thin systems).

The procedure, clip by clip (modes in brackets)::

    [capture] -> [wait_localization] -> [review_target] -> [planning] -> [review_plan] -> [execute]
        -> [close] -> [planning_retract] -> [retract_review] -> [retract] -> (next clip: [capture]) ... [done]

Planning is never done here: approving a target (or closing a clip) puts a :class:`PlanRequest` in
``state.pending`` and in ``outputs.plan_request``; the shell has it planned outside the update and hands
the :class:`PlanResult` back in ``inputs.plan_result`` at a later step, which then goes straight on to the
operator's review of the plan. A result for another request is stale and ignored.

What the gate does on each input:

- ``localization``: reviewed only once it comes from the capture requested for this clip (an older
  ``capture_id`` is stale: the gate keeps waiting); with the identity swapped by the operator, duct and
  artery are exchanged (types.swap_localization) before anything reads it.
- ``controller``: a ControllerStatus whose ``done_plan_id`` is the executing plan ends the motion; one
  holding (or in fault) on that plan fails the clip and ends the procedure with a fault; no word within
  the plan's duration plus ``execution_timeout_s`` does the same.
- ``q``, ``v``: the measured arm state. Not 7 + 7 finite numbers where the gate acts on it (planning from
  it, closing the clip), the gate holds and says why; held for STATE_TIMEOUT_S, it ends with a fault.
- an input of the wrong type, or an exception from the operator or the adjustment: the gate withdraws
  the plan (the arm holds) and ends with a fault whose reason names it.

Every decision is appended to ``state.events`` (types.GateEvent), which the logger writes and the tests
check; ``state.records`` holds one types.ClipRecord per clip started (the report's rows).
"""

from __future__ import annotations

import dataclasses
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


@dataclass(frozen=True)
class GateInputs:
    """What the gate reads at one step.

    Attributes:
        t: simulation time, s.
        q: (7,) measured joint positions, rad. v: (7,) measured joint velocities, rad/s.
        localization: the latest types.Localization.
        controller: the controller's types.ControllerStatus (None: not connected).
        plan_result: the PlanResult of ``state.pending`` once it is ready, else None.
        cloud: the latest capture (types.Cloud; None: not connected). tool: the latest ToolObservation.
    """

    t: float
    q: np.ndarray
    v: np.ndarray
    localization: Localization
    controller: ControllerStatus | None = None
    plan_result: PlanResult | None = None
    cloud: object = None
    tool: object = None


@dataclass(frozen=True)
class GateState(_Immutable):
    """The gate's whole state (the OperatorGate's abstract state).

    Attributes:
        mode: one of the modes above.
        remaining: clips not started yet, ("vessel", index).
        clip: the clip being worked on (None before the first and after the last).
        target: its target under review or approved.
        plan: the plan under review (or the last one reviewed).
        approved: the plan forwarded to the controller (None: hold).
        capture_request: the capture counter (the point-cloud source captures when it increases).
        awaiting_capture: the request whose capture the gate waits for.
        records: one ClipRecord per clip started, in order.
        events: every GateEvent so far, in order.
        mode_since: time the current mode began, s.
        reason: why the gate holds or ended ("" when all is well).
        identity_swapped: the operator swapped perception's duct/artery identity (holds until swapped back).
        outcome: how the procedure ended: "completed", "aborted" or "fault" ("" while running).
        pending: the PlanRequest waiting for its result (None when none).
        requests: plan requests made so far (the last request_id).
        state_invalid_since: since when the gate has waited on a non-finite measured state, s (NaN: not).
        check: the last-millimetre check of the clip ("", "waypoint", "measure", "final"); check_cloud: its capture.
    """

    mode: str = CAPTURE
    remaining: tuple = ()
    clip: tuple | None = None
    target: ClipTarget | None = None
    plan: Plan | None = None
    approved: Plan | None = None
    capture_request: int = 0
    awaiting_capture: int = 0
    records: tuple[ClipRecord, ...] = ()
    events: tuple[GateEvent, ...] = ()
    mode_since: float = 0.0
    reason: str = ""
    identity_swapped: bool = False
    outcome: str = ""
    pending: PlanRequest | None = None
    requests: int = 0
    state_invalid_since: float = math.nan
    check: str = ""
    check_cloud: object = None


@dataclass(frozen=True)
class GateOutputs:
    """What one step produced (the shell's output ports read the same from the state).

    Attributes:
        plan: the plan for the controller (None: hold). capture_request: the capture counter.
        events: the events this step added. plan_request: a request to have planned now (None: none).
        status: the status line. done: the procedure has ended.
    """

    plan: Plan | None
    capture_request: int
    events: tuple[GateEvent, ...]
    plan_request: PlanRequest | None
    status: str
    done: bool


def initial_state(clips) -> GateState:
    """The state before the first step: every clip of ``clips`` ("vessel", index) still to do."""
    return GateState(remaining=tuple(tuple(c) for c in clips))


def status_text(s: GateState) -> str:
    """The ``status`` line: mode, clip and why it holds (e.g. "review_plan clip=cystic_duct:0")."""
    clip = f"{s.clip[0]}:{s.clip[1]}" if s.clip else "-"
    return f"{s.mode} clip={clip}" + (f" ({s.reason})" if s.reason else "")


class _Draft:
    """A mutable working copy of a GateState for one step (the input state is never changed)."""

    def __init__(self, state: GateState, t: float):
        self.__dict__.update({f.name: getattr(state, f.name) for f in dataclasses.fields(GateState)})
        self.records = list(state.records)
        self.t = t
        self.new_events: list[GateEvent] = []

    def freeze(self) -> GateState:
        values = {f.name: getattr(self, f.name) for f in dataclasses.fields(GateState)}
        values.update(records=tuple(self.records), events=self.events + tuple(self.new_events))
        return GateState(**values)

    def event(self, kind: str, **fields) -> None:
        where = dict(vessel=self.clip[0], index=int(self.clip[1])) if self.clip else {}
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


def step(state: GateState, inputs: GateInputs, operator, *, adjust_fn=None,
         execution_timeout_s: float = 60.0, tool_check=None) -> tuple[GateState, GateOutputs]:
    """One update of the gate (see the module docstring).

    Args:
        state: the gate's state (not changed).
        inputs: what the ports read now.
        operator: answers the gate's questions (operators.py: choose_next, review_target, review_plan,
            close_clip; an interactive one may answer None, "not yet").
        adjust_fn: ``adjust_fn(target, localization, shift_m) -> ClipTarget`` for the operator's "adjust".
        execution_timeout_s: how long past a plan's duration the gate waits for the controller, s.
        tool_check: systems/calibration/check.ToolCheck (target correction, last-millimetre check) or None.
    Returns:
        (the next state, what this step produced).
    """
    s = _Draft(state, inputs.t)
    s.tool_check = tool_check
    request = None
    if state.mode != DONE:
        try:
            request = _advance(s, inputs, operator, adjust_fn, execution_timeout_s)
        except Exception as e:  # A stage failed: hold and end with a report that says why.
            request = None
            s.fault(f"{type(e).__name__}: {e}")
    if s.mode != state.mode:
        s.mode_since = inputs.t
    new = s.freeze()
    return new, GateOutputs(plan=new.approved, capture_request=new.capture_request, events=tuple(s.new_events),
                            plan_request=request, status=status_text(new), done=new.mode == DONE)


def _check_inputs(inputs: GateInputs) -> None:
    if not isinstance(inputs.localization, Localization):
        raise TypeError(f"the localization input is a {type(inputs.localization).__name__}, not a Localization")
    if inputs.controller is not None and not isinstance(inputs.controller, ControllerStatus):
        raise TypeError(f"the controller_status input is a {type(inputs.controller).__name__}, "
                        "not a ControllerStatus")


def _state_ready(s: _Draft, inputs: GateInputs) -> bool:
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


def _advance(s: _Draft, inputs: GateInputs, operator, adjust_fn, timeout_s: float) -> PlanRequest | None:
    _check_inputs(inputs)
    t = inputs.t
    loc = swap_localization(inputs.localization) if s.identity_swapped else inputs.localization
    if s.mode == CAPTURE:
        s.approved = None
        _next_clip(s, operator, loc)
    elif s.mode == WAIT_LOCALIZATION:
        # The localizer tags each result with the capture id it came from (0-based = request - 1).
        if loc.capture_id >= s.awaiting_capture - 1 and loc.capture_id >= 0:
            s.target = _target(loc, s.clip)
            s.mode = REVIEW_TARGET
    elif s.mode == REVIEW_TARGET:
        if _state_ready(s, inputs):
            return _review_target(s, inputs, operator, adjust_fn, loc)
    elif s.mode in (PLANNING, PLANNING_RETRACT):
        result = inputs.plan_result
        if result is None or s.pending is None or result.request_id != s.pending.request_id:
            return None  # not planned yet (or a stale result): hold
        s.pending = None
        if result.error:
            s.fault(result.error)
            return None
        s.plan = plan = s.tool_check.annotate(result.plan, s.events) if s.check == "final" else result.plan
        if s.mode == PLANNING:
            s.event("plan", plan_id=plan.plan_id, ok=bool(plan.ok), reason=plan.reason,
                    duration_s=float(plan.duration_s), **_clearance_fields(plan))
            s.mode = REVIEW_PLAN
        else:
            s.event("plan_retract", plan_id=plan.plan_id, ok=bool(plan.ok), reason=plan.reason,
                    **_clearance_fields(plan))
            if not plan.ok:
                # The tool is in the body and cannot back out on a verified path: hold and say why; never
                # go on to the next clip with the jaws at the vessel.
                s.finish(f"retraction failed, holding: {plan.reason}", "fault")
                return None
            s.mode = RETRACT_REVIEW
        _review_plan(s, operator, loc)  # the plan is there: the operator is asked at once
    elif s.mode in (REVIEW_PLAN, RETRACT_REVIEW):
        _review_plan(s, operator, loc)
    elif s.mode in (EXECUTE, RETRACT):
        _watch_execution(s, t, inputs.controller, timeout_s)
    elif s.mode == CLOSE:
        return _close(s, inputs, operator)
    elif s.mode == CHECK:  # the waypoint capture registered: plan the insertion, corrected
        if getattr(inputs.tool, "request", 0) >= s.awaiting_capture and _state_ready(s, inputs):
            X_WT = s.tool_check.at_waypoint(s.target.X_WT, s.plan.X_WT_target, inputs.tool, s.event)
            s.check = "final"
            return _request(s, "clip", inputs.q, X_WT, s.check_cloud)
    return None


def _clearance_fields(plan: Plan) -> dict:
    """The shaft clearance a plan was verified with, and the simulator's check beside it (m), as event fields."""
    v = plan.verification or {}
    return {k: float(v[name]) for k, name in (("clearance_m", "min_clearance_m"),
                                              ("check_clearance_m", "check_clearance_m"))
            if name in v and np.isfinite(v[name])}


def _capture_of(inputs: GateInputs):
    """The capture the localization came from (inputs.cloud when their capture ids match), else None."""
    cloud = inputs.cloud
    return cloud if cloud is not None and getattr(cloud, "capture_id", None) == inputs.localization.capture_id else None


def _request(s: _Draft, kind: str, q, X_WT=None, cloud=None) -> PlanRequest:
    s.requests += 1
    s.pending = PlanRequest(request_id=s.requests, kind=kind, q=np.array(q, float), vessel=s.clip[0],
                            index=int(s.clip[1]), X_WT=X_WT, cloud=cloud)
    s.mode = PLANNING if kind == "clip" else PLANNING_RETRACT
    return s.pending


def _request_capture(s: _Draft) -> None:
    s.capture_request += 1
    s.awaiting_capture, s.check = s.capture_request, ""
    s.mode = WAIT_LOCALIZATION
    s.event("capture", capture_request=s.capture_request)


def _next_clip(s: _Draft, operator, loc) -> None:
    s.clip = operator.choose_next(list(s.remaining), loc)
    if s.clip is None:
        s.finish("all clips done" if not s.remaining else "operator finished")
        return
    s.clip = (s.clip[0], int(s.clip[1]))
    s.remaining = tuple(c for c in s.remaining if c != s.clip)
    s.record()
    s.event("next_clip")
    _request_capture(s)


def _target(loc: Localization, clip) -> ClipTarget:
    for target in loc.targets:
        if (target.vessel, target.index) == tuple(clip):
            return target
    return ClipTarget(vessel=clip[0], index=int(clip[1]), fraction=float("nan"))


def _review_target(s: _Draft, inputs: GateInputs, operator, adjust_fn, loc) -> PlanRequest | None:
    d = operator.review_target(s.target, loc)
    if d is None:  # an interactive operator has not answered yet: hold and ask again
        return None
    s.event("review_target", action=d.action, shift_m=d.shift_m, note=d.note, found=bool(s.target.found))
    if d.action == "swap":
        s.identity_swapped = not s.identity_swapped
        s.target = _target(swap_localization(loc), s.clip)
        s.event("swap_identity", swapped=s.identity_swapped)
        return None  # Review the target of the other vessel's spline.
    if d.action == "adjust":
        if adjust_fn is None:
            raise RuntimeError("the operator adjusted a target but the gate has no adjust function")
        s.target = adjust_fn(s.target, loc, d.shift_m)
        return None  # Review the adjusted target again.
    if d.action != "approve":
        _handle_non_approval(s, d)
        return None
    X_WT = (s.target.X_WT if s.tool_check is None
            else s.tool_check.before_planning(s.target, inputs.tool, s.awaiting_capture, s.event))
    s.check_cloud = _capture_of(inputs)
    return _request(s, "clip", inputs.q, X_WT, s.check_cloud)


def _review_plan(s: _Draft, operator, loc) -> None:
    d = operator.review_plan(s.plan)
    if d is None:  # an interactive operator has not answered yet: hold and ask again
        return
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
        _handle_non_approval(s, d)


def _handle_non_approval(s: _Draft, d) -> None:
    s.approved = None
    if d.action == "reacquire":
        s.update_record(reacquisitions=s.record().reacquisitions + 1)
        _request_capture(s)
    elif d.action == "skip":
        if s.record().status == "pending":
            s.update_record(status="skipped", reason=d.note)
        s.mode = CAPTURE
    elif d.action == "abort":
        if s.record().status == "pending":
            s.update_record(status="aborted", reason=d.note or "operator aborted")
        s.finish("operator aborted", "aborted")


def _watch_execution(s: _Draft, t: float, ctrl: ControllerStatus | None, timeout_s: float) -> None:
    plan = s.approved
    if ctrl is not None and ctrl.done_plan_id == plan.plan_id:
        s.approved = None
        s.event("executed", plan_id=plan.plan_id)
        s.mode = CLOSE if s.mode == EXECUTE else CAPTURE
        if s.mode == CLOSE and s.check == "waypoint":  # at the waypoint: a capture for the last-millimetre check
            _request_capture(s)
            s.mode, s.check = CHECK, "measure"
    elif ctrl is not None and ctrl.holding and ctrl.plan_id == plan.plan_id:
        _fail_clip(s, f"controller holds: {ctrl.reason or ctrl.mode}")
    elif t - s.mode_since > plan.duration_s + timeout_s:
        _fail_clip(s, "execution timed out")


def _fail_clip(s: _Draft, reason: str) -> None:
    s.update_record(status="failed", reason=reason)
    s.approved = None
    s.event("clip_failed", reason=reason)
    s.finish(reason, "fault")


def _close(s: _Draft, inputs: GateInputs, operator) -> PlanRequest | None:
    if not _state_ready(s, inputs):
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
    if close:
        s.update_record(status="closed", t_close_s=float(t), q_close=np.array(inputs.q, float), target=s.target,
                        plan_id=s.plan.plan_id, X_WT_planned=s.plan.X_WT_target)
        s.event("close", plan_id=s.plan.plan_id)
    else:
        s.update_record(status="skipped")
        s.event("close_declined")
    # After the last-millimetre check the newest capture shows the tool at the waypoint: verify against the clip's.
    return _request(s, "retract", inputs.q, cloud=s.check_cloud if s.check else _capture_of(inputs))
