"""The gate with a ToolCheck: the target corrected before planning, the stop at the waypoint, the
last-millimetre check and its refusal above the bound (gate_core.step alone, no diagram)."""

import numpy as np
from pydrake.math import RigidTransform
from test_operator_gate_core import DUCT0, Answers, at, inputs, localization, types_of

from lapclip.systems.calibration.check import ToolCheck
from lapclip.systems.calibration.config import CalibrationConfig
from lapclip.systems.operator import gate_core as core
from lapclip.systems.operator.gate_core import PlanResult, step
from lapclip.systems.operator.operators import Decision
from lapclip.systems.types import ControllerStatus, Plan


class FakeObservation:
    """Stands in for a ToolObservation: a fixed shaft offset everywhere (the check calls offset_at)."""

    def __init__(self, request, offset_W):
        self.request, self.offset = request, np.asarray(offset_W, float)


class FakeCheck(ToolCheck):
    """ToolCheck whose correction is the observation's fixed offset (the real one fits a shaft)."""

    def __init__(self, **config):
        super().__init__(CalibrationConfig(**config))

    def before_planning(self, target, obs, request, event=None):
        if obs is None or obs.request != request:
            return target.X_WT
        event("tool_correction", ok=True, reason="", correction_mm=tuple(-1e3 * obs.offset), change_mm=1.0)
        return RigidTransform(target.X_WT.rotation(), target.X_WT.translation() - obs.offset)

    def at_waypoint(self, X_WT, X_WT_planned, obs, event=None):
        p = X_WT.translation() - obs.offset
        change = float(np.linalg.norm(p - X_WT_planned.translation()))
        ok = change <= self.config.max_final_correction_m
        event("final_check", ok=ok, reason="" if ok else "refused", change_mm=change * 1e3)
        return RigidTransform(X_WT.rotation(), p) if ok else X_WT_planned


def clip_plan(plan_id, X_WT):
    t = np.arange(5, dtype=float)
    return Plan(plan_id=plan_id, vessel="cystic_duct", index=0, X_WT_target=X_WT, t_s=t, q=np.zeros((5, 7)),
                p_WT=np.zeros((5, 3)), R_WT=np.tile(np.eye(3), (5, 1, 1)),
                phase=np.array(["approach", "align", "align", "insert", "insert"], dtype=object),
                t_insert_end_s=4.0, duration_s=4.0, ok=True, reason="")


def run_to_waypoint(check, offset):
    """From review_target to the stop at the waypoint; returns (state, the first plan request)."""
    op = Answers(target=[Decision("approve")], plan=[Decision("approve", plan_id="p1")])
    s = at(core.REVIEW_TARGET)
    obs = FakeObservation(1, offset)
    s, out = step(s, core.GateInputs(t=1.0, q=inputs().q, v=np.zeros(7), localization=localization(0), tool=obs),
                  op, tool_check=check)
    req = out.plan_request
    s, out = step(s, inputs(t=1.1, result=PlanResult(req.request_id, clip_plan("p1", req.X_WT))), op,
                  tool_check=check)
    return s, req


def test_target_corrected_then_plan_stops_at_the_waypoint():
    check = FakeCheck()
    s, req = run_to_waypoint(check, [0.002, 0.0, 0.0])
    target = localization(0).targets[0].X_WT.translation()
    assert np.allclose(req.X_WT.translation(), target - [0.002, 0, 0])
    assert s.mode == core.EXECUTE and s.check == "waypoint"
    assert s.approved.plan_id == "p1/waypoint" and len(s.approved.t_s) == 4
    assert "tool_correction" in types_of(s.events)
    # The waypoint reached: a capture for the check, not the closing.
    s, out = step(s, inputs(t=5.0, ctrl=ControllerStatus(mode="done", done_plan_id="p1/waypoint")), Answers(),
                  tool_check=check)
    assert s.mode == core.CHECK and s.capture_request == 2 and out.capture_request == 2


def test_last_millimetre_check_corrects_the_insertion_within_the_bound():
    check = FakeCheck()
    s, _ = run_to_waypoint(check, [0.002, 0.0, 0.0])
    s, _ = step(s, inputs(t=5.0, ctrl=ControllerStatus(mode="done", done_plan_id="p1/waypoint")), Answers(),
                tool_check=check)
    # No registration of the waypoint capture yet: hold.
    held, out = step(s, core.GateInputs(t=5.01, q=inputs().q, v=np.zeros(7), localization=localization(0),
                                        tool=FakeObservation(1, [0.0025, 0, 0])), Answers(), tool_check=check)
    assert held.mode == core.CHECK and out.plan_request is None
    s, out = step(s, core.GateInputs(t=5.02, q=inputs().q, v=np.zeros(7), localization=localization(0),
                                     tool=FakeObservation(2, [0.0025, 0, 0])), Answers(), tool_check=check)
    target = localization(0).targets[0].X_WT.translation()
    assert s.mode == core.PLANNING and s.check == "final"
    assert np.allclose(out.plan_request.X_WT.translation(), target - [0.0025, 0, 0])
    final = [e for e in s.events if e.type == "final_check"][-1]
    assert final.ok and abs(final.change_mm - 0.5) < 1e-6
    # The corrected plan, approved, runs whole and the clip closes after it.
    op = Answers(plan=[Decision("approve", plan_id="p2")], close=[True])
    s, _ = step(s, inputs(t=5.1, result=PlanResult(out.plan_request.request_id,
                                                     clip_plan("p2", out.plan_request.X_WT))), op, tool_check=check)
    assert s.mode == core.EXECUTE and s.approved.plan_id == "p2"
    assert s.plan.verification["final_check"] == "last-millimetre check: target moved 0.50 mm"  # for the review
    s, _ = step(s, inputs(t=9.5, ctrl=ControllerStatus(mode="done", done_plan_id="p2")), op, tool_check=check)
    assert s.mode == core.CLOSE


def test_a_correction_above_the_bound_is_refused_with_the_reason():
    check = FakeCheck(max_final_correction_m=0.003)
    s, req = run_to_waypoint(check, [0.0, 0.0, 0.0])
    s, _ = step(s, inputs(t=5.0, ctrl=ControllerStatus(mode="done", done_plan_id="p1/waypoint")), Answers(),
                tool_check=check)
    s, out = step(s, core.GateInputs(t=5.02, q=inputs().q, v=np.zeros(7), localization=localization(0),
                                     tool=FakeObservation(2, [0.0, 0.004, 0])), Answers(), tool_check=check)
    final = [e for e in s.events if e.type == "final_check"][-1]
    assert not final.ok and final.reason == "refused"
    assert np.allclose(out.plan_request.X_WT.translation(), req.X_WT.translation())


def test_without_a_check_the_gate_runs_the_whole_plan():
    op = Answers(target=[Decision("approve")], plan=[Decision("approve", plan_id="p1")])
    s, out = step(at(core.REVIEW_TARGET), inputs(), op)
    s, _ = step(s, inputs(t=1.1, result=PlanResult(out.plan_request.request_id, clip_plan("p1", RigidTransform()))),
                op)
    assert s.approved.plan_id == "p1" and s.check == ""
    assert DUCT0 == s.clip
