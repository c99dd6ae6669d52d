"""The operator gate's logic as a pure function: ``step(state, inputs, operator) -> (state, outputs)``.

No Drake Context here: a :class:`GateState` (immutable), a :class:`GateInputs` (what the ports read) and
the operator object go in, the next state and a :class:`GateOutputs` come out; the OperatorGate LeafSystem
(gate.py) is the thin shell that reads ports, calls :func:`step` and writes state (docs/architecture.md,
"The diagram": heavy work in update events, outputs only read state, pure functions under thin systems).

The procedure, clip by clip (modes in brackets)::

    [capture] -> [wait_localization] -> [review_target] -> [planning] -> [review_plan] -> [execute]
        -> [close] -> [planning_retract] -> [retract_review] -> [retract] -> (next clip: [capture]) ... [done]
    STOP pressed, from any mode: [stopped] -> after_stop "retract" -> [planning_retract] -> ... (with the
        jaws clear of the vessels: the clip again from [capture]) | after_stop "abort" -> [done] (aborted)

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
- ``stop``: STOP is pressed (who pressed it): before anything else the gate withdraws the plan and drops a
  pending request (the controller's own ``hold`` input already holds the arm) and goes to "stopped"
  (gate_steps.stop, after_stop); "abort" at any question ends at once, the jaws holding where they are.
- an input of the wrong type, or an exception from the operator or the adjustment: the gate withdraws
  the plan (the arm holds) and ends with a fault whose reason names it.

Every decision is appended to ``state.events`` (types.GateEvent), which the logger writes and the tests
check; ``state.records`` holds one types.ClipRecord per clip started (the report's rows).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from lapclip.systems.operator import gate_steps as st
from lapclip.systems.operator.gate_steps import (  # noqa: F401 (the gate's names, used by its callers and tests)
    CAPTURE,
    CHECK,
    CLOSE,
    DONE,
    EXECUTE,
    PLANNING,
    PLANNING_RETRACT,
    RETRACT,
    RETRACT_REVIEW,
    REVIEW_PLAN,
    REVIEW_TARGET,
    SETTLE_MIN_S,
    SETTLE_TIMEOUT_S,
    SETTLED_JOINT_SPEED,
    STATE_TIMEOUT_S,
    STOPPED,
    WAIT_LOCALIZATION,
    Draft,
    PlanRequest,
    PlanResult,
)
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
        stop: who pressed STOP (the StopSwitch's ``pressed_by``) while it is pressed, else None.
    """

    t: float
    q: np.ndarray
    v: np.ndarray
    localization: Localization
    controller: ControllerStatus | None = None
    plan_result: PlanResult | None = None
    cloud: object = None
    tool: object = None
    stop: str | None = None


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
        stop_by, stopped_from, stop_where: after a STOP (until its retraction is over): who pressed it, the
            mode it interrupted, where the jaws were ("" otherwise).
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
    stop_by: str = ""
    stopped_from: str = ""
    stop_where: str = ""


def same_state(a: GateState, b: GateState) -> bool:
    """Whether two gate states hold the same values: field by field, objects by identity (the states'
    values are immutable), tuples element by element, numbers and strings by value (NaN equals NaN)."""
    return a is b or all(st.same_value(getattr(a, name), getattr(b, name)) for name in _STATE_FIELDS)


_STATE_FIELDS = tuple(GateState.__dataclass_fields__)


@dataclass(frozen=True)
class GateOutputs:
    """What one step produced (the shell's output ports read the same from the state).

    Attributes:
        plan: the plan for the controller (None: hold). capture_request: the capture counter.
        events: the events this step added. plan_request: a request to have planned now (None: none).
        status: the status line. done: the procedure has ended.
        release_stop: the operator answered after a STOP ("retract"): the shell releases the StopSwitch.
    """

    plan: Plan | None
    capture_request: int
    events: tuple[GateEvent, ...]
    plan_request: PlanRequest | None
    status: str
    done: bool
    release_stop: bool = False


def caused_by_interrupt(e: BaseException) -> bool:
    """Whether a Ctrl-C / SIGTERM (KeyboardInterrupt) is behind ``e``: one that lands inside a compiled
    module's import comes out as ``ImportError: initialization failed`` with the interrupt as its cause. Such
    an error is the signal, not a fault of the stage."""
    seen = set()
    while e is not None and id(e) not in seen:
        if isinstance(e, KeyboardInterrupt):
            return True
        seen.add(id(e))
        e = e.__cause__ or e.__context__
    return False


def initial_state(clips) -> GateState:
    """The state before the first step: every clip of ``clips`` ("vessel", index) still to do."""
    return GateState(remaining=tuple(tuple(c) for c in clips))


def status_text(s: GateState) -> str:
    """The ``status`` line: mode, clip and why it holds (e.g. "review_plan clip=cystic_duct:0"); while stopped
    "STOPPED, holding, jaws at cystic_duct clip 0 (stopped by page:1@127.0.0.1): retract ... or end"."""
    if s.mode == STOPPED:
        return st.stopped_text(s)
    clip = f"{s.clip[0]}:{s.clip[1]}" if s.clip else "-"
    return f"{s.mode} clip={clip}" + (f" ({s.reason})" if s.reason else "")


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
    s = Draft(state, inputs.t)
    s.tool_check = tool_check
    request = None
    if state.mode != DONE:
        try:
            if inputs.stop is not None and state.mode != STOPPED:  # STOP first, whatever the gate was doing
                st.stop(s, str(inputs.stop))
            request = _advance(s, inputs, operator, adjust_fn, execution_timeout_s)
        except Exception as e:  # A stage failed: hold and end with a report that says why.
            if caused_by_interrupt(e):
                raise KeyboardInterrupt(str(e)) from e
            request = None
            s.fault(f"{type(e).__name__}: {e}")
    if s.mode != state.mode:
        s.mode_since = inputs.t
    new = s.freeze()
    return new, GateOutputs(plan=new.approved, capture_request=new.capture_request, events=tuple(s.new_events),
                            plan_request=request, status=status_text(new), done=new.mode == DONE,
                            release_stop=s.release_stop)


def _check_inputs(inputs: GateInputs) -> None:
    if not isinstance(inputs.localization, Localization):
        raise TypeError(f"the localization input is a {type(inputs.localization).__name__}, not a Localization")
    if inputs.controller is not None and not isinstance(inputs.controller, ControllerStatus):
        raise TypeError(f"the controller_status input is a {type(inputs.controller).__name__}, "
                        "not a ControllerStatus")


def _advance(s: Draft, inputs: GateInputs, operator, adjust_fn, timeout_s: float) -> PlanRequest | None:
    _check_inputs(inputs)
    t = inputs.t
    loc = swap_localization(inputs.localization) if s.identity_swapped else inputs.localization
    if s.mode == CAPTURE:
        s.approved = None
        st.next_clip(s, operator, loc)
    elif s.mode == WAIT_LOCALIZATION:
        # The localizer tags each result with the capture id it came from (0-based = request - 1).
        if loc.capture_id >= s.awaiting_capture - 1 and loc.capture_id >= 0:
            s.target = st.target_of(loc, s.clip)
            s.mode = REVIEW_TARGET
    elif s.mode == REVIEW_TARGET:
        if st.state_ready(s, inputs):
            return st.review_target(s, inputs, operator, adjust_fn, loc)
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
                    duration_s=float(plan.duration_s), **st.clearance_fields(plan))
            s.mode = REVIEW_PLAN
        else:
            s.event("plan_retract", plan_id=plan.plan_id, ok=bool(plan.ok), reason=plan.reason,
                    **st.clearance_fields(plan))
            if not plan.ok and s.stop_by:  # after a STOP: hold, say why, ask again (retract or end)
                s.mode, s.reason = STOPPED, f"stopped by {s.stop_by}; the retraction was refused: {plan.reason}"
                return None
            if not plan.ok:
                # The tool is in the body and cannot back out on a verified path: hold and say why; never
                # go on to the next clip with the jaws at the vessel.
                s.finish(f"retraction failed, holding: {plan.reason}", "fault")
                return None
            s.mode = RETRACT_REVIEW
        st.review_plan(s, operator, loc)  # the plan is there: the operator is asked at once
    elif s.mode in (REVIEW_PLAN, RETRACT_REVIEW):
        st.review_plan(s, operator, loc)
    elif s.mode in (EXECUTE, RETRACT):
        st.watch_execution(s, t, inputs.controller, timeout_s)
    elif s.mode == CLOSE:
        return st.close_clip(s, inputs, operator)
    elif s.mode == STOPPED:
        return st.after_stop(s, inputs, operator)
    elif s.mode == CHECK:  # the waypoint capture registered: plan the insertion, corrected
        if getattr(inputs.tool, "request", 0) >= s.awaiting_capture and st.state_ready(s, inputs):
            X_WT = s.tool_check.at_waypoint(s.target.X_WT, s.plan.X_WT_target, inputs.tool, s.event)
            s.check = "final"
            return st.request_plan(s, "clip", inputs.q, X_WT, s.check_cloud)
    return None
