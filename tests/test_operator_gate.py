"""The operator gate alone: no motion without approval, approvals by plan id, re-acquire, abort, faults."""

import numpy as np
import pytest
from pydrake.math import RigidTransform
from pydrake.systems.analysis import Simulator

from lapclip.systems.operator.config import ClipAdjustment, OperatorConfig
from lapclip.systems.operator.gate import OperatorGate
from lapclip.systems.operator.operators import Decision, ScriptedOperator, TerminalOperator, parse_order
from lapclip.systems.types import ClipTarget, ControllerStatus, Localization, Plan


def make_plan(plan_id, vessel="cystic_duct", index=0, ok=True, reason=""):
    t = np.array([0.0, 1.0])
    return Plan(plan_id=plan_id, vessel=vessel, index=index, X_WT_target=RigidTransform(), t_s=t,
                q=np.zeros((2, 7)), p_WT=np.zeros((2, 3)), R_WT=np.tile(np.eye(3), (2, 1, 1)),
                phase=np.array(["approach", "insert"]), t_insert_end_s=1.0, duration_s=1.0, ok=ok, reason=reason)


class FakePlanner:
    def __init__(self, ok=True):
        self.ok, self.calls = ok, []

    def plan_clip(self, q, X_WT, scene_query=None, *, vessel, index):
        self.calls.append(("clip", vessel, index, X_WT.translation().copy()))
        return make_plan(f"clip-{vessel}-{index}-{len(self.calls)}", vessel, index, ok=self.ok,
                         reason="" if self.ok else "joint limit exceeded")

    def plan_retract(self, q, scene_query=None, *, vessel, index):
        self.calls.append(("retract", vessel, index, None))
        return make_plan(f"retract-{vessel}-{index}-{len(self.calls)}", vessel, index)


def localization(capture_id, found=True):
    targets = []
    for v in ("cystic_duct", "cystic_artery"):
        for i in range(3):
            p = np.array([0.6, 0.0, 0.04 + 0.001 * i]) if found else np.full(3, np.nan)
            targets.append(ClipTarget(vessel=v, index=i, fraction=0.35 + 0.15 * i, p_W=p,
                                      X_WT=RigidTransform(p if found else np.zeros(3)), found=found))
    return Localization(targets=targets, capture_id=capture_id)


class Harness:
    """The gate in a Simulator with hand-fixed inputs."""

    def __init__(self, operator, planner, clips, adjust_fn=None):
        self.gate = OperatorGate(operator, planner, clips=clips, adjust_fn=adjust_fn)
        self.sim = Simulator(self.gate)
        self.ctx = self.sim.get_mutable_context()
        self.gate.GetInputPort("panda.state_estimated").FixValue(self.ctx, np.zeros(14))
        self.set(localization(-1), ControllerStatus())

    def set(self, loc=None, ctrl=None):
        if loc is not None:
            self.gate.GetInputPort("localization").FixValue(self.ctx, loc)
        if ctrl is not None:
            self.gate.GetInputPort("controller_status").FixValue(self.ctx, ctrl)

    def step(self, n=1):
        self.sim.AdvanceTo(self.ctx.get_time() + 0.01 * n + 1e-9)

    def out(self, name):
        return self.gate.GetOutputPort(name).Eval(self.ctx)


def test_plan_reaches_the_controller_only_after_approval_and_only_until_done():
    planner = FakePlanner()
    h = Harness(ScriptedOperator(OperatorConfig(max_clips=1)), planner, clips=[("cystic_duct", 0)])
    h.step(2)
    assert h.out("capture_request") == 1 and h.out("plan") is None
    h.set(localization(0))
    h.step(3)
    plan = h.out("plan")
    assert plan is not None and plan.plan_id.startswith("clip-cystic_duct-0")
    events = h.out("events")
    approve = [e for e in events if e.type == "approve"]
    assert approve and approve[0].plan_id == plan.plan_id
    # The controller finishes: the plan is withdrawn, the clip is closed, a retraction is planned.
    h.set(ctrl=ControllerStatus(done_plan_id=plan.plan_id))
    h.step(35)  # the clip closes once the arm is at rest (here at once) and 0.3 s have passed
    retract = h.out("plan")
    assert retract is not None and retract.plan_id.startswith("retract")
    assert any(e.type == "close" for e in h.out("events"))
    h.set(ctrl=ControllerStatus(done_plan_id=retract.plan_id))
    h.step(5)
    assert h.gate.is_done(h.ctx) and h.out("plan") is None
    record = h.gate.records(h.ctx)[0]
    assert record.status == "closed" and record.plan_id == plan.plan_id


def test_failed_verification_never_reaches_the_controller():
    h = Harness(ScriptedOperator(OperatorConfig(max_clips=1)), FakePlanner(ok=False), clips=[("cystic_duct", 0)])
    h.set(localization(0))
    for _ in range(10):
        h.step()
        assert h.out("plan") is None
    assert h.gate.records(h.ctx)[0].status == "skipped"
    assert "joint limit" in h.gate.records(h.ctx)[0].reason


class WrongIdOperator(ScriptedOperator):
    def review_plan(self, plan):
        return Decision("approve", plan_id="some-other-plan")


def test_an_approval_must_name_the_plan_it_approves():
    h = Harness(WrongIdOperator(OperatorConfig(max_clips=1)), FakePlanner(), clips=[("cystic_duct", 0)])
    h.set(localization(0))
    for _ in range(10):
        h.step()
        assert h.out("plan") is None
    assert any(e.type == "approval_mismatch" for e in h.out("events"))


def test_missing_spline_triggers_reacquisition_then_gives_up():
    cfg = OperatorConfig(order=["cystic_artery:1"], max_reacquisitions=2)
    h = Harness(ScriptedOperator(cfg), FakePlanner(), clips=[("cystic_artery", 1)])
    h.set(localization(0, found=False))
    h.step(2)
    for capture in range(1, 4):
        h.set(localization(capture, found=False))
        h.step(2)
    record = h.gate.records(h.ctx)[0]
    assert record.reacquisitions == 2 and record.status == "skipped"
    assert h.out("capture_request") == 3
    assert h.out("plan") is None


def test_adjustment_moves_the_target_before_planning():
    planner = FakePlanner()
    moved = []

    def adjust(target, loc, shift):
        moved.append(shift)
        return target.replace(p_W=target.p_W + [shift, 0, 0], X_WT=RigidTransform(target.p_W + [shift, 0, 0]))

    cfg = OperatorConfig(max_clips=1, adjustments=[ClipAdjustment("cystic_duct", 0, 0.002)])
    h = Harness(ScriptedOperator(cfg), planner, clips=[("cystic_duct", 0)], adjust_fn=adjust)
    h.set(localization(0))
    h.step(5)
    assert moved == [0.002]
    assert planner.calls[0][3][0] == pytest.approx(0.602)


class AbortingOperator(ScriptedOperator):
    def review_plan(self, plan):
        return Decision("abort", note="surgeon says stop")


def test_abort_holds_and_finishes():
    h = Harness(AbortingOperator(OperatorConfig()), FakePlanner(), clips=[("cystic_duct", 0), ("cystic_duct", 1)])
    h.set(localization(0))
    h.step(5)
    assert h.gate.is_done(h.ctx) and h.out("plan") is None
    assert h.gate.records(h.ctx)[0].status == "aborted"
    assert "done" in h.out("status")


def test_controller_hold_fails_the_clip_and_stops():
    h = Harness(ScriptedOperator(OperatorConfig()), FakePlanner(), clips=[("cystic_duct", 0)])
    h.set(localization(0))
    h.step(3)
    plan = h.out("plan")
    h.set(ctrl=ControllerStatus(mode="fault", holding=True, plan_id=plan.plan_id, reason="RCM error 0.9 mm"))
    h.step(2)
    assert h.out("plan") is None and h.gate.is_done(h.ctx)
    assert "RCM error" in h.gate.records(h.ctx)[0].reason


class ExplodingPlanner(FakePlanner):
    def plan_clip(self, *args, **kwargs):
        raise RuntimeError("planner crashed")


def test_a_stage_exception_holds_and_reports():
    h = Harness(ScriptedOperator(OperatorConfig()), ExplodingPlanner(), clips=[("cystic_duct", 0)])
    h.set(localization(0))
    h.step(3)
    assert h.gate.is_done(h.ctx) and h.out("plan") is None
    assert any(e.type == "fault" and "planner crashed" in e.reason for e in h.out("events"))


def test_operator_order_and_terminal_prompts():
    assert parse_order(["cystic_artery:2"]) == [("cystic_artery", 2)]
    with pytest.raises(ValueError, match="bad clip"):
        parse_order(["liver:0"])
    import io

    out = io.StringIO()
    op = TerminalOperator(OperatorConfig(), stdin=io.StringIO("m -2\na\n"), stdout=out)
    target = localization(0).targets[0]
    d = op.review_target(target, None)
    assert d.action == "adjust" and d.shift_m == pytest.approx(-0.002)
    plan = make_plan("p1")
    assert op.review_plan(plan) == Decision("approve", plan_id="p1")
    assert "plan p1" in out.getvalue()


class NoRetractPlanner(FakePlanner):
    def plan_retract(self, q, scene_query=None, *, vessel, index):
        plan = make_plan("retract-bad", vessel, index, ok=False, reason="joint path jumps 51 deg")
        return plan


def test_a_failed_retraction_holds_instead_of_moving_on():
    h = Harness(ScriptedOperator(OperatorConfig()), NoRetractPlanner(), clips=[("cystic_duct", 0), ("cystic_duct", 1)])
    h.set(localization(0))
    h.step(3)
    plan = h.out("plan")
    h.set(ctrl=ControllerStatus(done_plan_id=plan.plan_id))
    h.step(35)
    assert h.gate.is_done(h.ctx) and h.out("plan") is None
    assert "retraction failed" in h.out("status")
    assert h.out("capture_request") == 1  # no second clip was started


def test_the_clip_closes_only_when_the_arm_is_at_rest():
    h = Harness(ScriptedOperator(OperatorConfig()), FakePlanner(), clips=[("cystic_duct", 0)])
    h.set(localization(0))
    h.step(3)
    plan = h.out("plan")
    h.gate.GetInputPort("panda.state_estimated").FixValue(h.ctx, np.r_[np.zeros(7), np.full(7, 0.01)])
    h.set(ctrl=ControllerStatus(done_plan_id=plan.plan_id))
    h.step(50)  # still moving after 0.5 s: no clip yet
    assert not any(e.type == "close" for e in h.out("events"))
    h.gate.GetInputPort("panda.state_estimated").FixValue(h.ctx, np.zeros(14))
    h.step(2)
    assert any(e.type == "close" for e in h.out("events"))  # at rest, and 0.3 s after the motion


def test_operator_swap_exchanges_duct_and_artery_for_the_rest_of_the_run():
    """A swapped prediction costs one decision: after 'swap' the duct clip is planned on the spline that
    perception called artery, and later clips keep the swap."""
    def loc(capture_id):
        targets = []
        for v, y in (("cystic_duct", 0.01), ("cystic_artery", -0.02)):
            for i in range(3):
                p = np.array([0.6 + 0.01 * i, y, 0.04])
                targets.append(ClipTarget(vessel=v, index=i, fraction=0.35 + 0.15 * i, p_W=p,
                                          X_WT=RigidTransform(p), found=True))
        return Localization(targets=targets, capture_id=capture_id)

    planner = FakePlanner()
    op = ScriptedOperator(OperatorConfig(swap_identity=True, max_clips=2))
    h = Harness(op, planner, clips=[("cystic_duct", 0), ("cystic_artery", 1)])
    h.step(2)
    h.set(loc(0))
    h.step(4)
    events = h.out("events")
    assert [e.action for e in events if e.type == "review_target"][:2] == ["swap", "approve"]
    assert any(e.type == "swap_identity" and e.swapped for e in events)
    kind, vessel, index, p = planner.calls[0]
    assert (kind, vessel, index) == ("clip", "cystic_duct", 0)
    assert p[1] == pytest.approx(-0.02)                     # perception's "artery" spline
    assert h.out("plan") is not None


def test_terminal_operator_says_what_is_valid_and_offers_swap():
    import io
    out = io.StringIO()
    op = TerminalOperator(OperatorConfig(), stdin=io.StringIO("x\nm\nw\n"), stdout=out)
    target = ClipTarget(vessel="cystic_duct", index=0, fraction=0.35, p_W=np.zeros(3), found=True)
    assert op.review_target(target, None).action == "swap"
    text = out.getvalue()
    assert "'x' is not an answer here: type one of a, m, r, s, w, q" in text
    assert "adjust needs a distance in mm" in text


class _Slow(ScriptedOperator):
    """An interactive operator: answers None ("not yet") to each question for a few updates."""

    def __init__(self, config, delay=3):
        super().__init__(config)
        self.delay, self.asked = delay, {}

    def _later(self, key, answer):
        self.asked[key] = self.asked.get(key, 0) + 1
        return answer() if self.asked[key] > self.delay else None

    def review_target(self, target, localization):
        return self._later(("t", target.vessel, target.index),
                           lambda: super(_Slow, self).review_target(target, localization))

    def review_plan(self, plan):
        return self._later(("p", plan.plan_id), lambda: super(_Slow, self).review_plan(plan))

    def close_clip(self, target):
        return self._later(("c", target.vessel, target.index), lambda: True)


def test_an_operator_that_has_not_answered_yet_holds_the_gate():
    planner = FakePlanner()
    op = _Slow(OperatorConfig(max_clips=1))
    h = Harness(op, planner, clips=[("cystic_duct", 0)])
    h.step(2)
    h.set(localization(0))
    h.step(3)
    assert h.out("plan") is None and not planner.calls          # the target question is still open
    h.step(3)
    assert planner.calls and h.out("plan") is None              # planned, the plan question is open
    h.step(4)
    plan = h.out("plan")
    assert plan is not None
    h.set(ctrl=ControllerStatus(done_plan_id=plan.plan_id))
    for _ in range(400):
        h.step()
        if op.asked.get(("c", "cystic_duct", 0), 0) > op.delay:
            break
    assert op.asked[("c", "cystic_duct", 0)] > op.delay
    assert any(e.type == "close" for e in h.out("events"))
