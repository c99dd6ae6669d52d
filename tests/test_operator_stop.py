"""STOP at the gate and the operators: the stopped mode (pure steps), the switch and its source, the gate's
shell (release, observe), the operators' after_stop, and Abort ending cleanly at every question."""

import io

import numpy as np
import pytest
from pydrake.math import RigidTransform
from pydrake.systems.analysis import Simulator

from lapclip.systems.operator import gate_core as core
from lapclip.systems.operator.config import OperatorConfig
from lapclip.systems.operator.decision import Decision
from lapclip.systems.operator.gate import OperatorGate
from lapclip.systems.operator.gate_core import GateInputs, GateState, PlanRequest, PlanResult, step
from lapclip.systems.operator.meshcat_ui import BUTTONS, MeshcatOperator
from lapclip.systems.operator.operators import MakeOperator, ScriptedOperator, TerminalOperator
from lapclip.systems.operator.stop import StopSwitch
from lapclip.systems.operator.stop_source import StopSource
from lapclip.systems.types import ClipRecord, ClipTarget, ControllerStatus, Localization, Plan

DUCT0, DUCT1 = ("cystic_duct", 0), ("cystic_duct", 1)
Q = np.linspace(0.1, 0.7, 7)
BY = "page:1@127.0.0.1"


def make_plan(plan_id, ok=True, reason="", duration_s=2.0):
    t = np.array([0.0, duration_s])
    return Plan(plan_id=plan_id, vessel="cystic_duct", index=0, X_WT_target=RigidTransform([0.6, 0.0, 0.05]), t_s=t,
                q=np.zeros((2, 7)), p_WT=np.zeros((2, 3)), R_WT=np.tile(np.eye(3), (2, 1, 1)),
                phase=np.array(["approach", "insert"]), t_insert_end_s=duration_s, duration_s=duration_s, ok=ok,
                reason=reason)


def localization(capture_id):
    targets = [ClipTarget(vessel=v, index=i, fraction=0.5, p_W=np.array([0.6, 0.01 * i, 0.04]),
                          X_WT=RigidTransform([0.6, 0.01 * i, 0.04]), found=True)
               for v in ("cystic_duct", "cystic_artery") for i in range(3)]
    return Localization(targets=targets, capture_id=capture_id)


def inputs(t=1.0, stop=None, result=None, ctrl=None):
    return GateInputs(t=t, q=Q, v=np.zeros(7), localization=localization(0), controller=ctrl, plan_result=result,
                      stop=stop)


def at(mode, **fields):
    base = dict(mode=mode, clip=DUCT0, remaining=(DUCT1,), records=(ClipRecord(*DUCT0),), capture_request=1,
                awaiting_capture=1, target=localization(0).targets[0], mode_since=0.0)
    base.update(fields)
    return GateState(**base)


class Answers:
    """Answers from lists (None once a list is empty) and records every question."""

    def __init__(self, target=(), plan=(), close=(), after=()):
        self.target, self.plan, self.close, self.after = list(target), list(plan), list(close), list(after)
        self.asked = []

    def choose_next(self, remaining, loc):
        return remaining[0] if remaining else None

    def review_target(self, target, loc):
        self.asked.append("target")
        return self.target.pop(0) if self.target else None

    def review_plan(self, plan):
        self.asked.append(("plan", plan.plan_id))
        return self.plan.pop(0) if self.plan else None

    def close_clip(self, target):
        self.asked.append("close")
        return self.close.pop(0) if self.close else None

    def after_stop(self, text):
        self.asked.append(("after_stop", text))
        return self.after.pop(0) if self.after else None


# ---- the stopped mode, step by step ---------------------------------------------------------------------

def test_a_press_during_a_motion_withdraws_the_plan_and_says_where_the_jaws_are():
    plan = make_plan("clip-1")
    op = Answers()
    s, out = step(at(core.EXECUTE, approved=plan, plan=plan, mode_since=1.0), inputs(t=2.0, stop=BY), op)
    assert s.mode == core.STOPPED and out.plan is None and s.approved is None and not out.done
    stopped = [e for e in out.events if e.type == "stopped"]
    assert len(stopped) == 1 and stopped[0].by == BY and stopped[0].plan_id == "clip-1"
    assert stopped[0].note == "jaws on the way to cystic_duct clip 0 (50% of the motion)"
    assert out.status.startswith("STOPPED, holding, jaws on the way to cystic_duct clip 0")
    assert f"stopped by {BY}" in out.status and "retract along the approach" in out.status
    assert s.records[0].reason.startswith(f"stopped by {BY}: jaws on the way")
    assert op.asked == [("after_stop", out.status)]                   # asked at once; None: the arm holds
    s2, out2 = step(s, inputs(t=2.5, stop=BY), op)                    # still pressed: no second event
    assert s2.mode == core.STOPPED and out2.events == () and out2.plan is None


@pytest.mark.parametrize("mode", [core.CLOSE, core.PLANNING_RETRACT, core.RETRACT_REVIEW])
def test_a_press_with_the_jaws_at_the_vessel_says_so(mode):
    s, out = step(at(mode), inputs(stop=BY), Answers())
    assert out.status.startswith("STOPPED, holding, jaws at cystic_duct clip 0")
    assert core.status_text(s) == out.status


def test_after_stop_retract_releases_plans_a_retraction_and_reviews_it():
    plan = make_plan("clip-1")
    op = Answers(after=[Decision("retract", by=BY)], plan=[Decision("approve", plan_id="retract-1", by=BY)])
    s, out = step(at(core.EXECUTE, approved=plan, plan=plan), inputs(stop=BY), op)
    assert out.release_stop and s.mode == core.PLANNING_RETRACT
    req = out.plan_request
    assert req.kind == "retract" and (req.vessel, req.index) == DUCT0
    np.testing.assert_array_equal(req.q, Q)                           # from where the arm stopped
    after = [e for e in out.events if e.type == "after_stop"]
    assert after[0].action == "retract" and after[0].by == BY
    assert s.records[0].status == "stopped"
    s, out = step(s, inputs(t=1.01, result=PlanResult(req.request_id, plan=make_plan("retract-1"))), op)
    assert s.mode == core.RETRACT and out.plan.plan_id == "retract-1" and not out.release_stop
    assert [e.by for e in out.events if e.type in ("review_retract", "approve")] == [BY, BY]
    s, out = step(s, inputs(t=3.0, ctrl=ControllerStatus(done_plan_id="retract-1")), op)
    assert s.mode == core.CAPTURE and s.stop_by == "" and s.stopped_from == ""


def test_after_stop_abort_ends_aborted_with_who_stopped():
    op = Answers(after=[Decision("abort", by="terminal")])
    s, out = step(at(core.CLOSE), inputs(stop=BY), op)
    assert out.done and s.outcome == "aborted" and s.reason == f"stopped by {BY}" and out.plan is None
    assert out.plan_request is None and not out.release_stop
    assert s.records[0].status == "aborted" and s.records[0].reason.startswith(f"stopped by {BY}: jaws at")
    assert [e.by for e in out.events if e.type == "after_stop"] == ["terminal"]


def test_a_press_drops_a_pending_plan_and_its_late_result():
    req = PlanRequest(request_id=3, kind="clip", q=Q, vessel="cystic_duct", index=0, X_WT=RigidTransform())
    s, out = step(at(core.PLANNING, pending=req, requests=3), inputs(stop=BY), Answers())
    assert s.mode == core.STOPPED and s.pending is None
    s, out = step(s, inputs(t=1.1, stop=BY, result=PlanResult(3, plan=make_plan("clip-late"))), Answers())
    assert s.mode == core.STOPPED and s.plan is None and out.plan is None


def test_with_the_jaws_clear_of_the_vessels_retract_resumes_the_clip_from_a_new_capture():
    op = Answers(after=[Decision("retract")])
    s, out = step(at(core.REVIEW_TARGET), inputs(stop="scripted"), op)
    assert "jaws clear of the vessels (before cystic_duct clip 0)" in core.status_text(
        step(at(core.REVIEW_TARGET), inputs(stop="scripted"), Answers())[0])
    assert out.release_stop and out.plan_request is None and s.mode == core.CAPTURE
    assert s.remaining == (DUCT0, DUCT1) and s.records[0].status == "pending" and s.records[0].reason == ""
    s, out = step(s, inputs(t=1.01), op)
    assert s.clip == DUCT0 and s.mode == core.WAIT_LOCALIZATION and len(s.records) == 1


def test_a_refused_retraction_after_stop_holds_and_asks_again():
    op = Answers(after=[Decision("retract")])
    s, out = step(at(core.CLOSE), inputs(stop=BY), op)
    bad = make_plan("retract-x", ok=False, reason="joint limit")
    s, out = step(s, inputs(t=1.01, result=PlanResult(out.plan_request.request_id, plan=bad)), op)
    assert s.mode == core.STOPPED and not out.done and out.plan is None
    assert "the retraction was refused: joint limit" in out.status


def test_not_an_answer_after_stop_and_an_operator_without_after_stop():
    s, out = step(at(core.CLOSE), inputs(stop=BY), Answers(after=[Decision("skip")]))
    assert s.mode == core.STOPPED and "not an answer after STOP" in out.events[-1].reason

    class Old(Answers):
        after_stop = None

    s, out = step(at(core.CLOSE), inputs(stop=BY), Old())
    assert out.done and s.outcome == "aborted"


def test_a_press_after_the_end_changes_nothing():
    s = at(core.DONE, outcome="completed", clip=None)
    s2, out = step(s, inputs(stop=BY), Answers())
    assert s2.mode == core.DONE and out.events == () and s2.outcome == "completed"


# ---- Abort at every question ------------------------------------------------------------------------------

def test_abort_at_the_close_question_ends_without_a_retraction():
    plan = make_plan("clip-1")
    s, out = step(at(core.CLOSE, plan=plan, mode_since=0.0), inputs(t=3.0),
                  Answers(close=[Decision("abort", by="meshcat")]))
    assert out.done and s.outcome == "aborted" and out.plan_request is None and out.plan is None
    assert s.records[0].status == "aborted"
    assert [e.by for e in out.events if e.type == "close_declined"] == ["meshcat"]


@pytest.mark.parametrize("mode", [core.REVIEW_PLAN, core.RETRACT_REVIEW])
def test_abort_at_a_plan_review_ends(mode):
    s, out = step(at(mode, plan=make_plan("p")), inputs(), Answers(plan=[Decision("abort")]))
    assert out.done and s.outcome == "aborted" and out.plan is None and out.plan_request is None


# ---- the switch, its source, the gate's shell ---------------------------------------------------------------

def test_the_switch_latches_the_first_press_and_releases_only_when_nobody_pressed_since():
    sw = StopSwitch()
    assert not sw.pressed() and sw.pressed_by() == ""
    sw.press("a")
    sw.press("b")
    assert sw.pressed() and sw.pressed_by() == "a" and [p.by for p in sw.presses()] == ["a", "b"]
    assert not sw.release(if_presses=1) and sw.pressed()
    assert sw.release(if_presses=2) and not sw.pressed()


def test_stop_source_follows_the_switch_at_every_new_time():
    sw = StopSwitch()
    src = StopSource(sw)
    ctx = src.CreateDefaultContext()
    assert src.GetOutputPort("hold").Eval(ctx) is False
    sw.press("page:2@10.0.0.5")
    ctx.SetTime(0.001)
    assert src.GetOutputPort("hold").Eval(ctx) is True and src.GetOutputPort("by").Eval(ctx) == "page:2@10.0.0.5"
    with pytest.raises(TypeError, match="StopSwitch"):
        StopSource(object())


class _Planner:
    def plan_clip(self, q, X_WT, scene_query=None, *, vessel, index):
        return make_plan(f"clip-{vessel}-{index}")

    def plan_retract(self, q, scene_query=None, *, vessel, index):
        return make_plan(f"retract-{vessel}-{index}")


def test_the_gate_reads_the_switch_releases_it_on_retract_and_calls_observe():
    sw = StopSwitch()
    seen = []

    class Op(Answers):
        def observe(self, state, t):
            seen.append((state.mode, round(t, 3)))
            raise RuntimeError("a display error never reaches the gate")

    op = Op(target=[Decision("approve")], plan=[Decision("approve", plan_id="clip-cystic_duct-0")],
            after=[None, Decision("retract", by="page:1")])
    gate = OperatorGate(op, _Planner(), clips=[DUCT0], stop=sw)
    sim = Simulator(gate)
    ctx = sim.get_mutable_context()
    gate.GetInputPort("panda.state_estimated").FixValue(ctx, np.concatenate((Q, np.zeros(7))))
    gate.GetInputPort("localization").FixValue(ctx, localization(0))
    gate.GetInputPort("controller_status").FixValue(ctx, ControllerStatus())
    sim.AdvanceTo(0.035)
    assert gate.GetOutputPort("plan").Eval(ctx).plan_id == "clip-cystic_duct-0"
    assert gate.GetOutputPort("target").Eval(ctx).vessel == "cystic_duct"
    sw.press("page:1")
    sim.AdvanceTo(0.045)
    assert gate.GetOutputPort("plan").Eval(ctx) is None and sw.pressed()   # stopped, after_stop not yet
    assert gate.GetOutputPort("status").Eval(ctx).startswith("STOPPED, holding")
    sim.AdvanceTo(0.055)
    assert not sw.pressed()                                                # retract: released by the gate
    assert seen and seen[0] == ("wait_localization", 0.0) and ("stopped", 0.04) in seen
    events = gate.GetOutputPort("events").Eval(ctx)
    assert [e.type for e in events if e.type in ("stopped", "after_stop")] == ["stopped", "after_stop"]


# ---- the operators ---------------------------------------------------------------------------------------

def test_scripted_operator_presses_at_a_time_or_a_motion_fraction_and_answers_after_a_delay():
    sw = StopSwitch()
    op = ScriptedOperator(OperatorConfig(), stop_at_s=5.0, after_stop="abort", after_stop_delay_s=0.2)
    op.attach_stop(sw)
    op.observe(at(core.REVIEW_TARGET), 4.99)
    assert not sw.pressed()
    op.observe(at(core.REVIEW_TARGET), 5.0)
    assert sw.pressed_by() == "scripted" and op.stop_pressed_at_s == 5.0
    assert op.after_stop("STOPPED") is None
    op.observe(at(core.STOPPED), 5.2)
    d = op.after_stop("STOPPED")
    assert d.action == "abort" and d.by == "scripted"
    sw2 = StopSwitch()
    op2 = MakeOperator(OperatorConfig(), stop=sw2)
    assert isinstance(op2, ScriptedOperator) and op2._switch is sw2
    op3 = ScriptedOperator(stop_at_fraction=0.25)
    op3.attach_stop(sw2)
    plan = make_plan("clip-1", duration_s=4.0)
    op3.observe(at(core.EXECUTE, approved=plan, mode_since=10.0), 10.9)
    assert not sw2.pressed()
    op3.observe(at(core.EXECUTE, approved=plan, mode_since=10.0), 11.0)
    assert sw2.pressed() and op3.after_stop("x").action == "retract"
    assert op3.review_plan(plan).by == "scripted"
    with pytest.raises(ValueError, match="after_stop"):
        ScriptedOperator(after_stop="skip")
    with pytest.raises(ValueError, match="stop_at_fraction"):
        ScriptedOperator(stop_at_fraction=-1.0)


def test_terminal_operator_after_stop_and_quit_at_the_close_question():
    out = io.StringIO()
    op = TerminalOperator(OperatorConfig(), stdin=io.StringIO("x\nr\nq\nq\n"), stdout=out)
    d = op.after_stop("STOPPED, holding, jaws at cystic_duct clip 0")
    assert d.action == "retract" and d.by == "terminal" and "retract / quit" in out.getvalue()
    assert op.after_stop("STOPPED").action == "abort"
    close = op.close_clip(localization(0).targets[0])
    assert close.action == "abort"


class FakeMeshcat:
    """The Meshcat calls MeshcatOperator makes; ``click(name)`` clicks a button as a browser would."""

    def __init__(self):
        self.clicks, self.buttons, self.paths = {}, set(), set()

    def AddButton(self, label, keycode=""):
        self.buttons.add(label)
        self.clicks.setdefault(label, 0)

    def DeleteButton(self, label):
        self.buttons.discard(label)

    def GetButtonClicks(self, label):
        return self.clicks.get(label, 0)

    def AddSlider(self, *a):
        pass

    def GetSliderValue(self, name):
        return 0.0

    def SetSliderValue(self, name, value):
        pass

    def click(self, name):
        self.clicks[BUTTONS[name]] += 1

    def Delete(self, path):
        self.paths.discard(path)

    def HasPath(self, path):
        return path in self.paths

    def SetObject(self, path, *a, **k):
        self.paths.add(path)

    SetTriangleMesh = SetObject

    def SetTransform(self, path, *a):
        pass


def test_meshcat_stop_button_and_after_stop_buttons():
    m, sw = FakeMeshcat(), StopSwitch()
    op = MeshcatOperator(m, OperatorConfig())
    op.attach_stop(sw)
    assert BUTTONS["stop"] in m.buttons and BUTTONS["retract"] in m.buttons
    m.click("stop")
    op.observe(at(core.EXECUTE), 1.0)
    assert sw.pressed_by() == "meshcat"
    assert op.after_stop("STOPPED, holding, jaws at cystic_duct clip 0") is None
    assert "STOPPED, holding" in op.status
    m.click("retract")
    d = op.after_stop("STOPPED, holding, jaws at cystic_duct clip 0")
    assert d.action == "retract" and d.by == "meshcat"


def test_meshcat_abort_during_a_motion_stops_the_arm_and_then_ends():
    m, sw = FakeMeshcat(), StopSwitch()
    op = MeshcatOperator(m, OperatorConfig())
    op.attach_stop(sw)
    m.click("abort")
    op.observe(at(core.EXECUTE), 1.0)
    assert sw.pressed()                                          # holds at once, not after the whole plan
    assert op.after_stop("STOPPED").action == "abort"


def test_meshcat_abort_at_the_close_question_is_an_abort_not_a_skip():
    m = FakeMeshcat()
    op = MeshcatOperator(m, OperatorConfig())
    target = localization(0).targets[0]
    assert op.close_clip(target) is None
    m.click("abort")
    d = op.close_clip(target)
    assert d.action == "abort"
    m.click("abort")                                             # a click made before a question still counts
    assert op.review_plan(make_plan("p")).action == "abort"
    m.click("skip")
    assert op.close_clip(target) is None                         # a skip made before the question is stale
    m.click("skip")
    assert op.close_clip(target) is False


def test_controller_status_holding_covers_stopped():
    from lapclip.systems.rcm.controller import ControllerMemory

    m = ControllerMemory(mode="stopped", reason="stopped by x")
    assert m.status().holding and m.status().mode == "stopped"
