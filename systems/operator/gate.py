"""The operator gate: nothing but "hold" reaches the controller until the operator approves a plan.

The gate runs the clipping procedure as a small state machine, clip by clip:

    capture -> localize -> review target -> plan -> review plan -> execute -> close clip
            -> plan retraction -> review -> execute retraction -> (next clip: capture again)

It asks the operator (operators.py) at each decision (an interactive operator may answer None: "not yet",
and is asked again at the next update while the arm holds); an "approve" of a plan names its plan id, and the
gate forwards exactly that plan; any change (an adjusted target, a new capture) makes a new plan with a
new id, which needs a new approval. While anything else happens the ``plan`` output is None and the
controller holds position. Planning is injected (``planner``: an object with ``plan_clip(q, X_WT, ...)``
and ``plan_retract(q, ...)``, e.g. lapclip.systems.rcm.planner.ClipPlanner), and so is the target
adjustment (``adjust_fn(target, localization, shift_m) -> ClipTarget``), so the gate is testable alone.

Every decision is appended to the ``events`` output (dicts with "t", "type", ...), which the logger
writes and the tests check ("no motion without approval" over a whole run).
"""

from __future__ import annotations

import copy
from dataclasses import dataclass, field

import numpy as np
from pydrake.common.value import AbstractValue, Value
from pydrake.systems.framework import EventStatus, LeafSystem

from lapclip.systems.operator.operators import Decision
from lapclip.systems.types import ClipTarget, Localization, Plan, swap_localization

# Closing waits until every joint moves slower than this (rad/s), at least SETTLE_MIN_S after the motion
# ended and at most SETTLE_TIMEOUT_S.
SETTLED_JOINT_SPEED = 5e-4
SETTLE_MIN_S = 0.3
SETTLE_TIMEOUT_S = 2.0

# Gate modes.
CAPTURE, WAIT_LOCALIZATION, REVIEW_TARGET, REVIEW_PLAN, EXECUTE, CLOSE, RETRACT_REVIEW, RETRACT, DONE = (
    "capture", "wait_localization", "review_target", "review_plan", "execute", "close",
    "retract_review", "retract", "done")


@dataclass
class ClipRecord:
    """What happened to one clip (the report's row, before ground-truth evaluation)."""

    vessel: str
    index: int
    status: str = "pending"  # "closed", "skipped", "failed", "aborted"
    reacquisitions: int = 0
    target: ClipTarget | None = None
    plan_id: str = ""
    t_close: float = float("nan")
    q_close: np.ndarray | None = None
    X_WT_planned: object = None  # the clip pose the executed plan reached (planner's X_WT_target)
    reason: str = ""


@dataclass
class GateState:
    mode: str = CAPTURE
    remaining: list = field(default_factory=list)
    clip: tuple | None = None
    target: ClipTarget | None = None
    plan: Plan | None = None
    approved: Plan | None = None
    capture_request: int = 0
    awaiting_capture: int = 0
    records: list = field(default_factory=list)
    events: list = field(default_factory=list)
    mode_since: float = 0.0
    reason: str = ""
    # The operator swapped perception's duct/artery identity (holds until swapped back).
    identity_swapped: bool = False
    # How the procedure ended: "completed" | "aborted" | "fault" ("" while running).
    outcome: str = ""

    def __deepcopy__(self, memo):
        # Drake clones abstract state on every update: copy the containers, share the (immutable) values.
        other = copy.copy(self)
        other.remaining, other.records, other.events = list(self.remaining), list(self.records), list(self.events)
        return other


class OperatorGate(LeafSystem):
    """Runs the procedure; forwards only approved plans.

    .. pydrake_system::

        name: OperatorGate
        input_ports:
        - localization
        - controller_status
        - panda.state_estimated
        output_ports:
        - capture_request
        - plan
        - events
        - status
        - records

    ``localization`` carries lapclip.systems.types.Localization; ``controller_status`` a dict with at
    least "done_plan_id" (the last plan the controller finished) and "holding"/"reason" (why it holds).
    ``capture_request`` is a counter: the point-cloud source captures when it increases. ``plan`` is the
    approved Plan or None (hold). ``records`` the list of ClipRecord so far (the report's rows).

    When the procedure is done (all clips, operator finished or aborted, a fault), the gate's
    termination event ends the simulation (``EventStatus.ReachedTermination`` with the reason), so a
    run is just ``Simulator.AdvanceTo(duration)``: the same code runs the simulated and the real arm.
    """

    def __init__(self, operator, planner, *, clips: list[tuple[str, int]], adjust_fn=None,
                 period_s: float = 0.01, execution_timeout_s: float = 60.0, scene_query=None):
        super().__init__()
        self._operator = operator
        self._planner = planner
        self._adjust_fn = adjust_fn
        self._scene_query = scene_query
        self._timeout = execution_timeout_s
        self._period = period_s
        self._clips = list(clips)
        self._loc_port = self.DeclareAbstractInputPort("localization", AbstractValue.Make(Localization()))
        self._ctrl_port = self.DeclareAbstractInputPort("controller_status", AbstractValue.Make({}))
        self._state_port = self.DeclareVectorInputPort("panda.state_estimated", 14)
        self._state_index = self.DeclareAbstractState(Value[object](GateState(remaining=list(self._clips))))
        self.DeclarePeriodicUnrestrictedUpdateEvent(period_s, 0.0, self._update)
        self.DeclareAbstractOutputPort("capture_request", lambda: AbstractValue.Make(0), self._calc_capture)
        self.DeclareAbstractOutputPort("plan", lambda: Value[object](None), self._calc_plan)
        self.DeclareAbstractOutputPort("events", lambda: Value[object]([]), self._calc_events)
        self.DeclareAbstractOutputPort("status", lambda: AbstractValue.Make(""), self._calc_status)
        self.DeclareAbstractOutputPort("records", lambda: Value[object]([]),
                                       lambda c, o: o.set_value(list(self._gs(c).records)))
        # Ends the simulation once done; offset by half a period so the final update has landed.
        self.DeclarePeriodicPublishEvent(period_s, 0.5 * period_s, self._check_done)

    # ---- outputs only read state ----
    def _gs(self, context) -> GateState:
        return context.get_abstract_state(self._state_index).get_value()

    def _calc_capture(self, context, output):
        output.set_value(self._gs(context).capture_request)

    def _calc_plan(self, context, output):
        output.set_value(self._gs(context).approved)

    def _calc_events(self, context, output):
        output.set_value(list(self._gs(context).events))

    def _calc_status(self, context, output):
        s = self._gs(context)
        clip = f"{s.clip[0]}:{s.clip[1]}" if s.clip else "-"
        output.set_value(f"{s.mode} clip={clip}" + (f" ({s.reason})" if s.reason else ""))

    def _check_done(self, context):
        s = self._gs(context)
        # Two periods after finishing, so that systems reading the final events (the clip evaluator,
        # the logger) have run their own updates on them.
        if s.mode == DONE and context.get_time() - s.mode_since >= 2 * self._period - 1e-9:
            return EventStatus.ReachedTermination(self, s.reason or "done")
        return EventStatus.DidNothing()

    def outcome(self, context) -> tuple[str, str]:
        """(outcome, reason): ("completed" | "aborted" | "fault", why) once done, ("", "") while running."""
        s = self._gs(context)
        return (s.outcome, s.reason) if s.mode == DONE else ("", "")

    def records(self, context) -> list[ClipRecord]:
        return self._gs(context).records

    def is_done(self, context) -> bool:
        return self._gs(context).mode == DONE

    # ---- the state machine ----
    def _update(self, context, state):
        s = copy.copy(self._gs(context))
        s.events = list(s.events)
        t = context.get_time()
        x = self._state_port.Eval(context)
        q = np.asarray(x[:7], float)
        self._v = np.asarray(x[7:], float)
        mode = s.mode
        try:
            self._step(s, t, q, context)
        except Exception as e:  # A stage failed: hold and end with a report that says why.
            s.approved = None
            self._event(s, t, "fault", reason=f"{type(e).__name__}: {e}")
            self._finish(s, t, f"{type(e).__name__}: {e}", "fault")
        if s.mode != mode:
            s.mode_since = t
        state.get_mutable_abstract_state(self._state_index).set_value(s)

    def _event(self, s: GateState, t: float, kind: str, **fields):
        event = {"t": float(t), "type": kind}
        if s.clip:
            event.update(vessel=s.clip[0], index=int(s.clip[1]))
        event.update(fields)
        s.events.append(event)

    def _record(self, s: GateState) -> ClipRecord:
        for r in s.records:
            if (r.vessel, r.index) == tuple(s.clip):
                return r
        r = ClipRecord(vessel=s.clip[0], index=int(s.clip[1]))
        s.records.append(r)
        return r

    def _finish(self, s: GateState, t: float, reason: str = "", outcome: str = "completed"):
        s.mode, s.approved, s.reason, s.outcome = DONE, None, reason, outcome
        self._event(s, t, "done", reason=reason, outcome=outcome)

    def _request_capture(self, s: GateState, t: float):
        s.capture_request += 1
        s.awaiting_capture = s.capture_request
        s.mode = WAIT_LOCALIZATION
        self._event(s, t, "capture", capture_request=s.capture_request)

    def _next_clip(self, s: GateState, t: float, loc):
        s.clip = self._operator.choose_next(s.remaining, loc)
        if s.clip is None:
            self._finish(s, t, "all clips done" if not s.remaining else "operator finished")
            return
        s.remaining.remove(s.clip)
        self._record(s)
        self._event(s, t, "next_clip")
        self._request_capture(s, t)

    def _step(self, s: GateState, t: float, q: np.ndarray, context):
        loc: Localization = self._loc_port.Eval(context)
        if s.identity_swapped:
            loc = swap_localization(loc)
        ctrl = self._ctrl_port.Eval(context) if self._ctrl_port.HasValue(context) else {}
        if s.mode == CAPTURE:
            s.approved = None
            self._next_clip(s, t, loc)
        elif s.mode == WAIT_LOCALIZATION:
            # The localizer tags each result with the capture id it came from (0-based = request - 1).
            if loc.capture_id >= s.awaiting_capture - 1 and loc.capture_id >= 0:
                s.target = self._target(loc, s.clip)
                s.mode = REVIEW_TARGET
        elif s.mode == REVIEW_TARGET:
            self._review_target(s, t, q, loc)
        elif s.mode in (REVIEW_PLAN, RETRACT_REVIEW):
            d: Decision = self._operator.review_plan(s.plan)
            if d is None:  # an interactive operator has not answered yet: hold and ask again
                return
            self._event(s, t, f"review_{'retract' if s.mode == RETRACT_REVIEW else 'plan'}", action=d.action,
                        plan_id=s.plan.plan_id, approved_id=d.plan_id, note=d.note, plan_ok=bool(s.plan.ok))
            if d.action == "approve" and d.plan_id == s.plan.plan_id and s.plan.ok:
                s.approved = s.plan
                self._event(s, t, "approve", plan_id=s.plan.plan_id)
                s.mode = EXECUTE if s.mode == REVIEW_PLAN else RETRACT
            elif d.action == "approve":
                s.reason = f"approval of '{d.plan_id}' does not match plan '{s.plan.plan_id}'"
                self._event(s, t, "approval_mismatch", reason=s.reason)
            else:
                self._handle_non_approval(s, t, d, loc)
        elif s.mode in (EXECUTE, RETRACT):
            plan = s.approved
            if ctrl.get("done_plan_id") == plan.plan_id:
                s.approved = None
                self._event(s, t, "executed", plan_id=plan.plan_id)
                if s.mode == EXECUTE:
                    s.mode = CLOSE
                else:
                    s.mode = CAPTURE
            elif ctrl.get("holding") and ctrl.get("plan_id") == plan.plan_id:
                self._fail_clip(s, t, f"controller holds: {ctrl.get('reason', 'unknown')}")
            elif t - s.mode_since > plan.duration_s + self._timeout:
                self._fail_clip(s, t, "execution timed out")
        elif s.mode == CLOSE:
            # Close only once the arm has come to rest at the target (the motion's last millimetres
            # lag the command by the joint controller's tracking delay), or after settle_timeout_s.
            settled = np.max(np.abs(self._v)) < SETTLED_JOINT_SPEED and t - s.mode_since >= SETTLE_MIN_S
            if not settled and t - s.mode_since < SETTLE_TIMEOUT_S:
                return
            record = self._record(s)
            close = self._operator.close_clip(s.target)
            if close is None:  # not answered yet
                return
            if close:
                record.status, record.t_close, record.q_close = "closed", t, q.copy()
                record.target, record.plan_id = s.target, s.plan.plan_id
                record.X_WT_planned = s.plan.X_WT_target
                self._event(s, t, "close", plan_id=s.plan.plan_id)
            else:
                record.status = "skipped"
                self._event(s, t, "close_declined")
            self._plan_retract(s, t, q)

    def _target(self, loc: Localization, clip) -> ClipTarget:
        for target in loc.targets:
            if (target.vessel, target.index) == tuple(clip):
                return target
        return ClipTarget(vessel=clip[0], index=int(clip[1]), fraction=float("nan"))

    def _review_target(self, s: GateState, t: float, q: np.ndarray, loc: Localization):
        d = self._operator.review_target(s.target, loc)
        if d is None:  # an interactive operator has not answered yet: hold and ask again
            return
        self._event(s, t, "review_target", action=d.action, shift_m=d.shift_m, note=d.note,
                    found=bool(s.target.found))
        if d.action == "swap":
            s.identity_swapped = not s.identity_swapped
            loc = swap_localization(loc)
            s.target = self._target(loc, s.clip)
            self._event(s, t, "swap_identity", swapped=s.identity_swapped)
            return  # Review the target of the other vessel's spline.
        if d.action == "adjust":
            if self._adjust_fn is None:
                raise RuntimeError("the operator adjusted a target but the gate has no adjust function")
            s.target = self._adjust_fn(s.target, loc, d.shift_m)
            return  # Review the adjusted target again.
        if d.action != "approve":
            self._handle_non_approval(s, t, d, loc)
            return
        s.plan = self._planner.plan_clip(q, s.target.X_WT, self._scene_query, vessel=s.target.vessel,
                                         index=s.target.index)
        self._event(s, t, "plan", plan_id=s.plan.plan_id, ok=bool(s.plan.ok), reason=s.plan.reason,
                    duration_s=float(s.plan.duration_s))
        s.mode = REVIEW_PLAN

    def _handle_non_approval(self, s: GateState, t: float, d: Decision, loc):
        s.approved = None
        if d.action == "reacquire":
            self._record(s).reacquisitions += 1
            self._request_capture(s, t)
        elif d.action == "skip":
            record = self._record(s)
            if record.status == "pending":
                record.status, record.reason = "skipped", d.note
            if s.mode == RETRACT_REVIEW:
                s.mode = CAPTURE
            else:
                s.mode = CAPTURE
        elif d.action == "abort":
            record = self._record(s)
            if record.status == "pending":
                record.status, record.reason = "aborted", d.note or "operator aborted"
            self._finish(s, t, "operator aborted", "aborted")

    def _fail_clip(self, s: GateState, t: float, reason: str):
        record = self._record(s)
        record.status, record.reason = "failed", reason
        s.approved = None
        self._event(s, t, "clip_failed", reason=reason)
        self._finish(s, t, reason, "fault")

    def _plan_retract(self, s: GateState, t: float, q: np.ndarray):
        s.plan = self._planner.plan_retract(q, self._scene_query, vessel=s.clip[0], index=int(s.clip[1]))
        self._event(s, t, "plan_retract", plan_id=s.plan.plan_id, ok=bool(s.plan.ok), reason=s.plan.reason)
        if not s.plan.ok:
            # The tool is in the body and cannot back out on a verified path: hold and say why; never
            # go on to the next clip with the jaws at the vessel.
            self._finish(s, t, f"retraction failed, holding: {s.plan.reason}", "fault")
            return
        s.mode = RETRACT_REVIEW
