"""The operator gate: nothing but "hold" reaches the controller until the operator approves a plan.

The gate runs the clipping procedure clip by clip (docs/architecture.md, "The diagram"):

    capture -> localize -> review target -> plan -> review plan -> execute -> close clip
            -> plan retraction -> review -> execute retraction -> (next clip: capture again)

It asks the operator (operators.py) at each decision (an interactive operator may answer None: "not yet",
and is asked again at the next update while the arm holds); an "approve" of a plan names its plan id, and the
gate forwards exactly that plan; any change (an adjusted target, a new capture) makes a new plan with a
new id, which needs a new approval. While anything else happens the ``plan`` output is None and the
controller holds position.

The logic is the pure function ``gate_core.step`` (state, inputs, operator -> state, outputs), unit-tested
without a diagram; :class:`OperatorGate` is its thin LeafSystem: each periodic update reads the ports into a
``GateInputs``, calls ``step`` and writes the new ``GateState``; the outputs only read that state.

Planning is out of the update event: ``step`` only makes a plan request, which a
:class:`~lapclip.systems.operator.planning.PlanningWorker` plans in a worker thread; the gate collects the
result at a later update. In simulation (``wait_for_plans=True``) it is collected at the first update after
the request, waiting for it there if needed, so runs stay deterministic; on the real arm
(``wait_for_plans=False``) updates only poll and the diagram runs on while the planner works (planning.py).
Planning is injected (``planner``: an object with ``plan_clip(q, X_WT, ...)`` and ``plan_retract(q, ...)``,
e.g. lapclip.systems.rcm.planner.ClipPlanner), and so is the target adjustment
(``adjust_fn(target, localization, shift_m) -> ClipTarget``), so the gate is testable alone.

Every decision is appended to the ``events`` output (types.GateEvent), which the logger writes and the
tests check ("no motion without approval" over a whole run).

STOP (``stop``: the run's :class:`~lapclip.systems.operator.stop.StopSwitch`, also wired to the controller's
``hold`` input through a StopSource): each update reads the switch into ``GateInputs.stop``; the core goes
to mode "stopped" and asks ``operator.after_stop``; when the operator chose to retract, the gate releases
the switch (only if nobody pressed it again meanwhile). An operator with ``observe(state, t)`` is called
after every update with the new GateState (exceptions from it are logged and ignored).
"""

from __future__ import annotations

import logging

import numpy as np
from pydrake.common.value import AbstractValue, Value
from pydrake.systems.framework import EventStatus, LeafSystem

from lapclip.systems.operator.gate_core import (
    CAPTURE,
    DONE,
    WAIT_LOCALIZATION,
    GateInputs,
    GateState,
    initial_state,
    same_state,
    status_text,
    step,
)
from lapclip.systems.operator.planning import PlanningWorker
from lapclip.systems.ports import eval_or
from lapclip.systems.types import ClipRecord, Cloud, ControllerStatus, Localization

log = logging.getLogger(__name__)


class OperatorGate(LeafSystem):
    """Runs the procedure; forwards only approved plans.

    .. pydrake_system::

        name: OperatorGate
        input_ports:
        - localization
        - controller_status
        - panda.state_estimated
        - cloud
        - tool_observation
        output_ports:
        - capture_request
        - plan
        - events
        - status
        - records
        - target

    ``localization`` carries lapclip.systems.types.Localization; ``controller_status`` the controller's
    types.ControllerStatus (``done_plan_id``: the last plan it finished; ``holding`` and ``reason``: why it
    holds); ``panda.state_estimated`` (14,) measured [q rad; v rad/s]; ``cloud`` the point-cloud source's
    types.Cloud (optional: plans are verified against the capture their target came from).
    ``capture_request`` is a counter: the point-cloud source captures when it increases. ``plan`` is the
    approved Plan or None (hold). ``events`` the tuple of types.GateEvent so far, ``records`` the tuple of
    types.ClipRecord (the report's rows), ``status`` a line saying what the gate waits for, ``target`` the
    types.ClipTarget of the clip being worked on (None between clips and once done; the live scene marks it).

    When the procedure is done (all clips, operator finished or aborted, a fault), the gate's
    termination event ends the simulation (``EventStatus.ReachedTermination`` with the reason), so a
    run is just ``Simulator.AdvanceTo(duration)``: the same code runs the simulated and the real arm.

    Args:
        operator: answers the gate's questions (operators.py).
        planner: plans the motions (run in a PlanningWorker).
        clips: the clips to do, ("vessel", index).
        adjust_fn: moves a target along its spline for the operator's "adjust".
        period_s: the update period, s.
        execution_timeout_s: how long past a plan's duration the gate waits for the controller, s.
        scene_query: passed to the planner (clearance checks).
        wait_for_plans: collect each plan at the first update after its request, waiting for it
            (simulation: deterministic); False: poll and hold until it is ready (the real arm).
        tool_check: systems/calibration/check.ToolCheck, fed by the ``tool_observation`` input (the
            ToolRegistration's observation): target correction and the last-millimetre check; None: off.
        stop: the run's StopSwitch (None: no STOP; the gate never stops).
    """

    def __init__(self, operator, planner, *, clips: list[tuple[str, int]], adjust_fn=None,
                 period_s: float = 0.01, execution_timeout_s: float = 60.0, scene_query=None,
                 wait_for_plans: bool = True, tool_check=None, stop=None):
        super().__init__()
        self.stop = stop
        self._observe = getattr(operator, "observe", None)
        self._tool_check = tool_check
        self._operator = operator
        self._adjust_fn = adjust_fn
        self._timeout = execution_timeout_s
        self._period = period_s
        self._wait = wait_for_plans
        self.worker = PlanningWorker(planner, scene_query)
        self._loc_port = self.DeclareAbstractInputPort("localization", AbstractValue.Make(Localization()))
        self._ctrl_port = self.DeclareAbstractInputPort("controller_status", AbstractValue.Make(ControllerStatus()))
        self._state_port = self.DeclareVectorInputPort("panda.state_estimated", 14)
        self._cloud_port = self.DeclareAbstractInputPort("cloud", AbstractValue.Make(Cloud()))
        self._tool_port = self.DeclareAbstractInputPort("tool_observation", Value[object](None))
        self._state_index = self.DeclareAbstractState(Value[object](initial_state(clips)))
        self.DeclarePeriodicUnrestrictedUpdateEvent(period_s, 0.0, self._update)
        # Every output is a function of the gate's own state alone: cached until that changes (not recomputed
        # at every 1 kHz step of the arm, which the default prerequisites, all sources, would do).
        mine = {self.abstract_state_ticket(self._state_index)}
        self.DeclareAbstractOutputPort("capture_request", lambda: AbstractValue.Make(0),
                                       lambda c, o: o.set_value(self._gs(c).capture_request),
                                       prerequisites_of_calc=mine)
        self.DeclareAbstractOutputPort("plan", lambda: Value[object](None),
                                       lambda c, o: o.set_value(self._gs(c).approved),
                                       prerequisites_of_calc=mine)
        self.DeclareAbstractOutputPort("events", lambda: Value[object](()),
                                       lambda c, o: o.set_value(self._gs(c).events),
                                       prerequisites_of_calc=mine)
        self.DeclareAbstractOutputPort("status", lambda: AbstractValue.Make(""),
                                       lambda c, o: o.set_value(status_text(self._gs(c))),
                                       prerequisites_of_calc=mine)
        self.DeclareAbstractOutputPort("records", lambda: Value[object](()),
                                       lambda c, o: o.set_value(self._gs(c).records),
                                       prerequisites_of_calc=mine)
        self.DeclareAbstractOutputPort("target", lambda: Value[object](None),
                                       lambda c, o: o.set_value(self._current_target(self._gs(c))),
                                       prerequisites_of_calc=mine)
        # Ends the simulation once done; offset by half a period so the final update has landed.
        self.DeclarePeriodicPublishEvent(period_s, 0.5 * period_s, self._check_done)

    # ---- outputs and queries only read state ----
    def _gs(self, context) -> GateState:
        return context.get_abstract_state(self._state_index).get_value()

    @staticmethod
    def _current_target(s: GateState):
        return s.target if s.clip is not None and s.mode not in (DONE, CAPTURE, WAIT_LOCALIZATION) else None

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

    def records(self, context) -> tuple[ClipRecord, ...]:
        return self._gs(context).records

    def is_done(self, context) -> bool:
        return self._gs(context).mode == DONE

    # ---- the update: read ports, step, write state ----
    def _update(self, context, state):
        s = self._gs(context)
        x = np.asarray(self._state_port.Eval(context), float)
        loc = eval_or(self._loc_port, context, None)
        loc = Localization() if loc is None else loc
        ctrl = eval_or(self._ctrl_port, context, None)
        cloud = eval_or(self._cloud_port, context, None)
        presses, stop = 0, None
        if self.stop is not None:
            presses = len(self.stop.presses())
            stop = self.stop.pressed_by() if self.stop.pressed() else None
        result = (self.worker.result(s.pending, wait=self._wait)
                  if s.pending is not None and stop is None else None)
        inputs = GateInputs(t=context.get_time(), q=x[:7], v=x[7:], localization=loc, controller=ctrl,
                            plan_result=result, cloud=cloud,
                            tool=eval_or(self._tool_port, context, None),
                            stop=stop)
        new, out = step(s, inputs, self._operator, adjust_fn=self._adjust_fn, execution_timeout_s=self._timeout,
                        tool_check=self._tool_check)
        if out.release_stop and self.stop is not None:
            self.stop.release(if_presses=presses)
        if out.plan_request is not None:
            self.worker.submit(out.plan_request)  # planned while the diagram runs on
        unchanged = same_state(s, new)
        if not unchanged:
            state.get_mutable_abstract_state(self._state_index).set_value(new)
        if self._observe is not None:
            try:
                self._observe(new, inputs.t)
            except Exception as e:  # the operator's display must never stop the gate
                log.debug("operator.observe raised %s: %s", type(e).__name__, e)
        # A step that changed nothing says so: Drake then leaves the state, and what depends on it, alone.
        return EventStatus.DidNothing() if unchanged else EventStatus.Succeeded()
