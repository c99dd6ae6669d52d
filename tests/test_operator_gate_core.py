"""The gate's pure core (gate_core.step) alone: every transition from a constructed state and fixed inputs."""

import math

import numpy as np
import pytest
from pydrake.math import RigidTransform

from lapclip.systems.operator import gate_core as core
from lapclip.systems.operator.config import OperatorConfig
from lapclip.systems.operator.gate_core import GateInputs, GateState, PlanRequest, PlanResult, initial_state, step
from lapclip.systems.operator.operators import Decision, ScriptedOperator
from lapclip.systems.types import ClipRecord, ClipTarget, ControllerStatus, Localization, Plan

DUCT0, DUCT1 = ("cystic_duct", 0), ("cystic_duct", 1)
Q = np.linspace(0.1, 0.7, 7)


def make_plan(plan_id, vessel="cystic_duct", index=0, ok=True, reason="", duration_s=1.0):
    t = np.array([0.0, duration_s])
    return Plan(plan_id=plan_id, vessel=vessel, index=index, X_WT_target=RigidTransform([0.6, 0.0, 0.05]), t_s=t,
                q=np.zeros((2, 7)), p_WT=np.zeros((2, 3)), R_WT=np.tile(np.eye(3), (2, 1, 1)),
                phase=np.array(["approach", "insert"]), t_insert_end_s=duration_s, duration_s=duration_s, ok=ok,
                reason=reason)


def localization(capture_id, found=True):
    targets = []
    for v, y in (("cystic_duct", 0.01), ("cystic_artery", -0.02)):
        for i in range(3):
            p = np.array([0.6 + 0.01 * i, y, 0.04]) if found else np.full(3, np.nan)
            targets.append(ClipTarget(vessel=v, index=i, fraction=0.35 + 0.15 * i, p_W=p,
                                      X_WT=RigidTransform(p if found else np.zeros(3)), found=found))
    return Localization(targets=targets, capture_id=capture_id)


def inputs(t=1.0, loc=None, ctrl=None, result=None, q=Q, v=np.zeros(7)):
    return GateInputs(t=t, q=q, v=v, localization=localization(0) if loc is None else loc, controller=ctrl,
                      plan_result=result)


def at(mode, **fields):
    """A state in ``mode`` working on the duct's first clip (capture 1 taken), the duct's second still to do."""
    loc = localization(0)
    base = dict(mode=mode, clip=DUCT0, remaining=(DUCT1,), records=(ClipRecord(*DUCT0),), capture_request=1,
                awaiting_capture=1, target=loc.targets[0], mode_since=0.0)
    base.update(fields)
    return GateState(**base)


class Answers:
    """An operator that answers from lists (None once a list is empty: "not yet") and records each question."""

    def __init__(self, target=(), plan=(), close=()):
        self.target, self.plan, self.close = list(target), list(plan), list(close)
        self.asked = []

    def choose_next(self, remaining, loc):
        self.asked.append(("next", tuple(remaining)))
        return remaining[0] if remaining else None

    def review_target(self, target, loc):
        self.asked.append(("target", target, loc))
        return self.target.pop(0) if self.target else None

    def review_plan(self, plan):
        self.asked.append(("plan", plan.plan_id))
        return self.plan.pop(0) if self.plan else None

    def close_clip(self, target):
        self.asked.append(("close", target))
        return self.close.pop(0) if self.close else None


def types_of(events):
    return [e.type for e in events]


# ---- capture and localization --------------------------------------------------------------------------

def test_the_first_step_starts_the_first_clip_and_requests_a_capture():
    s0 = initial_state([DUCT0, DUCT1])
    s1, out = step(s0, inputs(t=0.0), Answers())
    assert s1.mode == core.WAIT_LOCALIZATION and s1.clip == DUCT0 and s1.remaining == (DUCT1,)
    assert out.capture_request == 1 and s1.awaiting_capture == 1 and out.plan is None
    assert types_of(out.events) == ["next_clip", "capture"] and out.events[1].capture_request == 1
    assert s1.records == (ClipRecord("cystic_duct", 0),)
    assert s0.mode == core.CAPTURE and s0.events == ()            # the input state is not changed


def test_same_state_compares_values_and_the_gate_idles_without_a_change():
    import dataclasses

    s0 = initial_state([DUCT0, DUCT1])
    s1, _ = step(s0, inputs(t=0.0), Answers())
    assert not core.same_state(s0, s1)
    assert core.same_state(s1, dataclasses.replace(s1, records=tuple(s1.records)))
    assert not core.same_state(s1, dataclasses.replace(s1, mode_since=s1.mode_since + 1.0))
    assert core.same_state(dataclasses.replace(s1, state_invalid_since=math.nan),
                           dataclasses.replace(s1, state_invalid_since=math.nan))
    waiting = at(core.WAIT_LOCALIZATION, capture_request=2, awaiting_capture=2, target=None)
    s2, out = step(waiting, inputs(loc=localization(0)), Answers())   # an older capture's localization
    assert core.same_state(waiting, s2) and out.events == ()


def test_no_clip_left_completes_and_an_operator_who_stops_finishes():
    s, out = step(initial_state([]), inputs(), Answers())
    assert out.done and s.outcome == "completed" and s.reason == "all clips done"

    class Stops(Answers):
        def choose_next(self, remaining, loc):
            return None

    s, out = step(initial_state([DUCT0]), inputs(), Stops())
    assert out.done and s.reason == "operator finished" and out.events[-1].outcome == "completed"


def test_a_stale_localization_is_not_reviewed_a_fresh_one_is():
    s = at(core.WAIT_LOCALIZATION, capture_request=2, awaiting_capture=2, target=None)
    s1, out = step(s, inputs(loc=localization(0)), Answers())     # capture 0 answers request 1, not 2
    assert s1.mode == core.WAIT_LOCALIZATION and s1.target is None and out.events == ()
    s2, _ = step(s1, inputs(loc=localization(1)), Answers())
    assert s2.mode == core.REVIEW_TARGET and (s2.target.vessel, s2.target.index) == DUCT0
    assert s2.target.p_W[1] == pytest.approx(0.01)


# ---- target review ---------------------------------------------------------------------------------------

def test_approving_the_target_requests_a_plan_and_forwards_nothing():
    op = Answers(target=[Decision("approve", note="ok")])
    s, out = step(at(core.REVIEW_TARGET), inputs(t=2.0), op)
    assert s.mode == core.PLANNING and s.mode_since == 2.0 and out.plan is None
    request = out.plan_request
    assert s.pending is request and request.request_id == 1 and request.kind == "clip"
    assert (request.vessel, request.index) == DUCT0
    np.testing.assert_array_equal(request.q, Q)
    np.testing.assert_array_equal(request.X_WT.translation(), [0.6, 0.01, 0.04])
    review = out.events[0]
    assert review.type == "review_target" and review.action == "approve" and review.found is True


def test_adjusting_moves_the_target_and_asks_again():
    moved = []

    def adjust(target, loc, shift_m):
        moved.append(shift_m)
        return target.replace(p_W=target.p_W + [shift_m, 0, 0])

    op = Answers(target=[Decision("adjust", shift_m=0.002)])
    s, out = step(at(core.REVIEW_TARGET), inputs(), op, adjust_fn=adjust)
    assert moved == [0.002] and s.mode == core.REVIEW_TARGET and out.plan_request is None
    assert s.target.p_W[0] == pytest.approx(0.602) and out.events[0].shift_m == 0.002


def test_adjusting_without_an_adjust_function_is_a_fault():
    s, out = step(at(core.REVIEW_TARGET), inputs(), Answers(target=[Decision("adjust", shift_m=0.002)]))
    assert out.done and s.outcome == "fault" and "no adjust function" in s.reason
    assert types_of(out.events) == ["review_target", "fault", "done"]


def test_swap_exchanges_duct_and_artery_until_swapped_back():
    op = Answers(target=[Decision("swap"), Decision("approve")])
    s1, out = step(at(core.REVIEW_TARGET), inputs(), op)
    assert s1.identity_swapped and s1.mode == core.REVIEW_TARGET
    assert s1.target.vessel == "cystic_duct" and s1.target.p_W[1] == pytest.approx(-0.02)   # perception's artery
    assert out.events[-1].type == "swap_identity" and out.events[-1].swapped is True
    s2, out = step(s1, inputs(), op)
    seen = op.asked[-1][2]                                         # the operator sees the swapped localization
    assert seen.targets[0].vessel == "cystic_duct" and seen.targets[0].p_W[1] == pytest.approx(-0.02)
    assert out.plan_request.X_WT.translation()[1] == pytest.approx(-0.02)
    s3, _ = step(at(core.REVIEW_TARGET, identity_swapped=True), inputs(), Answers(target=[Decision("swap")]))
    assert not s3.identity_swapped and s3.target.p_W[1] == pytest.approx(0.01)


def test_reacquire_requests_a_new_capture_and_counts_it():
    s, out = step(at(core.REVIEW_TARGET), inputs(), Answers(target=[Decision("reacquire")]))
    assert s.mode == core.WAIT_LOCALIZATION and out.capture_request == 2 and s.awaiting_capture == 2
    assert s.records[0].reacquisitions == 1 and s.records[0].status == "pending"
    assert types_of(out.events) == ["review_target", "capture"]


def test_skip_gives_the_clip_up_and_the_next_step_starts_the_next_clip():
    s1, _ = step(at(core.REVIEW_TARGET), inputs(), Answers(target=[Decision("skip", note="not reachable")]))
    assert s1.mode == core.CAPTURE and s1.records[0].status == "skipped"
    assert s1.records[0].reason == "not reachable"
    s2, out = step(s1, inputs(), Answers())
    assert s2.clip == DUCT1 and out.capture_request == 2 and len(s2.records) == 2


def test_an_unanswered_question_holds_and_is_asked_again():
    op = Answers()
    s = at(core.REVIEW_TARGET)
    s1, out = step(s, inputs(), op)
    s2, _ = step(s1, inputs(), op)
    assert s2.mode == core.REVIEW_TARGET and out.events == () and out.plan_request is None
    assert [a[0] for a in op.asked] == ["target", "target"]


# ---- plan review -------------------------------------------------------------------------------------------

def planning(request_id=3, kind="clip"):
    request = PlanRequest(request_id, kind, Q, *DUCT0, X_WT=RigidTransform())
    return at(core.PLANNING if kind == "clip" else core.PLANNING_RETRACT, pending=request, requests=request_id)


def test_a_stale_plan_result_is_ignored_until_the_requested_one_arrives():
    plan = make_plan("clip-duct-0-7")
    op = Answers(plan=[Decision("approve", plan_id=plan.plan_id)])
    s1, out = step(planning(), inputs(result=PlanResult(2, plan=plan)), op)
    assert s1.mode == core.PLANNING and s1.pending is not None and out.events == () and op.asked == []
    s2, out = step(s1, inputs(result=None), op)
    assert s2.mode == core.PLANNING and out.plan is None


def test_the_requested_plan_is_reviewed_at_once_and_an_approval_forwards_it():
    plan = make_plan("clip-duct-0-7", duration_s=3.5)
    op = Answers(plan=[Decision("approve", plan_id=plan.plan_id)])
    s, out = step(planning(), inputs(result=PlanResult(3, plan=plan)), op)
    assert s.mode == core.EXECUTE and out.plan is plan and s.approved is plan and s.pending is None
    assert types_of(out.events) == ["plan", "review_plan", "approve"]
    assert out.events[0].duration_s == 3.5 and out.events[0].ok is True
    assert s.records[0].plan_ids == (plan.plan_id,)


def test_declining_a_plan_skips_the_clip_and_forwards_nothing():
    plan = make_plan("clip-duct-0-7")
    s, out = step(at(core.REVIEW_PLAN, plan=plan), inputs(), Answers(plan=[Decision("skip", note="too close")]))
    assert s.mode == core.CAPTURE and out.plan is None and s.records[0].status == "skipped"
    assert s.records[0].reason == "too close" and s.records[0].plan_ids == ()


def test_an_approval_of_another_id_or_of_a_failed_plan_forwards_nothing():
    plan = make_plan("clip-duct-0-7")
    s, out = step(at(core.REVIEW_PLAN, plan=plan), inputs(), Answers(plan=[Decision("approve", plan_id="old")]))
    assert s.mode == core.REVIEW_PLAN and out.plan is None and "does not match" in s.reason
    assert out.events[-1].type == "approval_mismatch"
    bad = make_plan("clip-duct-0-8", ok=False, reason="joint limit")
    s, out = step(at(core.REVIEW_PLAN, plan=bad), inputs(), Answers(plan=[Decision("approve", plan_id=bad.plan_id)]))
    assert out.plan is None and "failed verification" in s.reason and "joint limit" in s.reason


def test_a_planner_error_holds_and_ends_with_a_fault():
    s, out = step(planning(), inputs(result=PlanResult(3, error="RuntimeError: planner crashed")), Answers())
    assert out.done and out.plan is None and s.outcome == "fault" and s.pending is None
    fault = [e for e in out.events if e.type == "fault"]
    assert fault and fault[0].reason == "RuntimeError: planner crashed"


# ---- execution, closing, retraction ------------------------------------------------------------------------

def executing(mode=core.EXECUTE, plan=None):
    plan = plan or make_plan("clip-duct-0-7", duration_s=2.0)
    return at(mode, plan=plan, approved=plan, mode_since=1.0), plan


def test_the_controller_finishing_the_plan_withdraws_it_and_waits_to_close():
    s, plan = executing()
    s1, out = step(s, inputs(t=2.0, ctrl=ControllerStatus(mode="executing", plan_id=plan.plan_id)), Answers())
    assert s1.mode == core.EXECUTE and out.plan is plan
    s2, out = step(s1, inputs(t=3.0, ctrl=ControllerStatus(mode="done", done=True, plan_id=plan.plan_id,
                                                           done_plan_id=plan.plan_id)), Answers())
    assert s2.mode == core.CLOSE and out.plan is None and s2.mode_since == 3.0
    assert types_of(out.events) == ["executed"] and out.events[0].plan_id == plan.plan_id


def test_a_controller_fault_on_the_plan_fails_the_clip_and_ends():
    s, plan = executing()
    ctrl = ControllerStatus(mode="fault", holding=True, plan_id=plan.plan_id, reason="RCM error 0.9 mm")
    s1, out = step(s, inputs(ctrl=ctrl), Answers())
    assert out.done and out.plan is None and s1.outcome == "fault"
    assert s1.records[0].status == "failed" and s1.records[0].reason == "controller holds: RCM error 0.9 mm"
    assert types_of(out.events) == ["clip_failed", "done"]
    other = ControllerStatus(mode="hold", holding=True, plan_id="some-earlier-plan", reason="refused")
    s2, out = step(s, inputs(ctrl=other), Answers())
    assert s2.mode == core.EXECUTE and out.plan is plan                # another plan's hold is not ours


def test_no_word_from_the_controller_times_the_execution_out():
    s, plan = executing()
    s1, _ = step(s, inputs(t=1.0 + 2.0 + 5.0 - 0.01), Answers(), execution_timeout_s=5.0)
    assert s1.mode == core.EXECUTE
    s2, out = step(s, inputs(t=1.0 + 2.0 + 5.0 + 0.01), Answers(), execution_timeout_s=5.0)
    assert out.done and s2.records[0].reason == "execution timed out"


def test_the_clip_closes_once_the_arm_is_at_rest_then_the_retraction_is_requested():
    plan = make_plan("clip-duct-0-7")
    s = at(core.CLOSE, plan=plan, mode_since=10.0)
    op = Answers(close=[True])
    s1, out = step(s, inputs(t=10.1), op)                                 # at rest, but too soon
    s2, out = step(s, inputs(t=11.0, v=np.full(7, 0.01)), op)             # late enough, still moving
    assert s1.mode == s2.mode == core.CLOSE and op.asked == []
    s3, out = step(s, inputs(t=10.4), op)
    record = s3.records[0]
    assert record.status == "closed" and record.t_close_s == 10.4 and record.plan_id == plan.plan_id
    np.testing.assert_array_equal(record.q_close, Q)
    assert record.X_WT_planned is plan.X_WT_target and record.target is s.target
    assert s3.mode == core.PLANNING_RETRACT and out.plan_request.kind == "retract" and s3.pending is out.plan_request
    assert types_of(out.events) == ["close"]
    s4, _ = step(s, inputs(t=12.1, v=np.full(7, 0.01)), Answers(close=[True]))   # settle time over: closes
    assert s4.records[0].status == "closed"
    # The close event says who answered (a plain yes from the page: the client of its last click).
    page = Answers(close=[True])
    page.decided_by = "page:1@127.0.0.1"
    _, out = step(s, inputs(t=10.4), page)
    assert out.events[0].by == "page:1@127.0.0.1"


def test_a_declined_close_skips_the_clip_and_still_retracts():
    s, out = step(at(core.CLOSE, plan=make_plan("p"), mode_since=0.0), inputs(t=1.0), Answers(close=[False]))
    assert s.records[0].status == "skipped" and out.plan_request.kind == "retract"
    assert types_of(out.events) == ["close_declined"]


def test_a_failed_retraction_holds_with_a_fault_and_starts_no_next_clip():
    bad = make_plan("retract-duct-0-9", ok=False, reason="joint path jumps 51 deg")
    s, out = step(planning(kind="retract"), inputs(result=PlanResult(3, plan=bad)), Answers())
    assert out.done and s.outcome == "fault" and s.reason.startswith("retraction failed, holding")
    assert out.capture_request == 1 and types_of(out.events) == ["plan_retract", "done"]


def test_an_approved_retraction_is_executed_then_the_next_clip_begins():
    back = make_plan("retract-duct-0-9")
    op = Answers(plan=[Decision("approve", plan_id=back.plan_id)])
    s1, out = step(planning(kind="retract"), inputs(result=PlanResult(3, plan=back)), op)
    assert s1.mode == core.RETRACT and out.plan is back
    assert types_of(out.events) == ["plan_retract", "review_retract", "approve"]
    done = ControllerStatus(mode="done", done=True, plan_id=back.plan_id, done_plan_id=back.plan_id)
    s2, out = step(s1, inputs(ctrl=done), op)
    assert s2.mode == core.CAPTURE and out.plan is None
    s3, out = step(s2, inputs(), op)
    assert s3.clip == DUCT1 and out.capture_request == 2


# ---- abort, faults, the end --------------------------------------------------------------------------------

@pytest.mark.parametrize("mode", [core.REVIEW_TARGET, core.REVIEW_PLAN])
def test_abort_holds_and_ends_the_procedure(mode):
    s = at(mode, plan=make_plan("p"))
    op = Answers(target=[Decision("abort", note="surgeon says stop")], plan=[Decision("abort")])
    s1, out = step(s, inputs(), op)
    assert out.done and out.plan is None and s1.outcome == "aborted" and s1.reason == "operator aborted"
    assert s1.records[0].status == "aborted"
    assert s1.records[0].reason == ("surgeon says stop" if mode == core.REVIEW_TARGET else "operator aborted")
    assert core.status_text(s1).startswith("done")


def test_a_non_finite_arm_state_holds_and_after_the_timeout_is_a_fault():
    op = Answers(target=[Decision("approve")])
    nan = np.full(7, np.nan)
    s1, out = step(at(core.REVIEW_TARGET), inputs(t=5.0, q=nan), op)
    assert s1.mode == core.REVIEW_TARGET and op.asked == [] and out.plan_request is None
    assert s1.state_invalid_since == 5.0 and "finite" in s1.reason
    s2, out = step(s1, inputs(t=5.0 + core.STATE_TIMEOUT_S, q=nan), op)
    assert out.done and s2.outcome == "fault" and "finite" in s2.reason
    s3, out = step(s1, inputs(t=5.5), op)                                 # valid again before the timeout
    assert out.plan_request is not None and math.isnan(s3.state_invalid_since) and s3.reason == ""
    s4, _ = step(at(core.CLOSE, plan=make_plan("p")), inputs(t=9.0, v=nan), Answers(close=[True]))
    assert s4.mode == core.CLOSE and s4.records[0].status == "pending"


@pytest.mark.parametrize("bad", ["localization", "controller"])
def test_an_input_of_the_wrong_type_is_a_fault(bad):
    s, plan = executing()
    kwargs = {"loc": {"targets": []}} if bad == "localization" else {"ctrl": {"done_plan_id": plan.plan_id}}
    s1, out = step(s, inputs(**kwargs), Answers())
    assert out.done and out.plan is None and s1.outcome == "fault"
    assert "TypeError" in s1.reason and ("Localization" if bad == "localization" else "ControllerStatus") in s1.reason


def test_once_done_nothing_changes():
    s, _ = step(initial_state([]), inputs(), Answers())
    s1, out = step(s, inputs(t=5.0), Answers(target=[Decision("approve")]))
    assert s1 == s and out.events == () and out.done


def test_a_whole_clip_through_step_alone():
    """The core driven by a scripted operator and a planner called by hand: the same decisions as in a run."""
    op = ScriptedOperator(OperatorConfig(max_clips=1))
    s, t, ctrl, requests = initial_state(op.order), 0.0, None, 0
    result = None
    for _ in range(200):
        t += 0.01
        s, out = step(s, inputs(t=t, loc=localization(s.capture_request - 1), ctrl=ctrl, result=result), op)
        result = None
        if out.plan_request is not None:
            requests += 1
            result = PlanResult(out.plan_request.request_id, plan=make_plan(f"{out.plan_request.kind}-{requests}"))
        if out.plan is not None:
            ctrl = ControllerStatus(mode="done", done=True, plan_id=out.plan.plan_id, done_plan_id=out.plan.plan_id)
        if out.done:
            break
    assert s.outcome == "completed" and s.records[0].status == "closed" and requests == 2
    assert s.records[0].plan_ids == ("clip-1", "retract-2")
    assert types_of(s.events) == ["next_clip", "capture", "review_target", "plan", "review_plan", "approve",
                                  "executed", "close", "plan_retract", "review_retract", "approve", "executed",
                                  "done"]


def test_an_interrupt_inside_a_stage_is_the_signal_not_a_fault():
    class Importing(Answers):
        def close_clip(self, target):  # a compiled module's import cut by Ctrl-C comes out like this
            try:
                raise KeyboardInterrupt("SIGINT")
            except KeyboardInterrupt as e:
                raise ImportError("initialization failed") from e

    s = at(core.CLOSE, plan=make_plan("p"), mode_since=0.0)
    with pytest.raises(KeyboardInterrupt):
        step(s, inputs(t=1.0), Importing())
    assert core.caused_by_interrupt(ImportError("x")) is False

    class Failing(Answers):
        def close_clip(self, target):
            raise ImportError("no module named nothing")

    s2, out = step(s, inputs(t=1.0), Failing())                        # a real failure is still a fault
    assert out.done and s2.outcome == "fault" and "ImportError" in s2.reason
