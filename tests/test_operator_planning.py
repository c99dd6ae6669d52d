"""Planning out of the gate's update: the worker, deterministic joins in simulation, polling on the real arm."""

import threading
import time

import numpy as np
from pydrake.math import RigidTransform
from pydrake.systems.analysis import Simulator

from lapclip.systems.operator.config import OperatorConfig
from lapclip.systems.operator.gate import OperatorGate
from lapclip.systems.operator.gate_core import PlanRequest
from lapclip.systems.operator.operators import ScriptedOperator
from lapclip.systems.operator.planning import PlanningWorker, run_request
from lapclip.systems.types import ClipTarget, ControllerStatus, Localization, Plan


def make_plan(plan_id, vessel="cystic_duct", index=0):
    t = np.array([0.0, 1.0])
    return Plan(plan_id=plan_id, vessel=vessel, index=index, X_WT_target=RigidTransform(), t_s=t,
                q=np.zeros((2, 7)), p_WT=np.zeros((2, 3)), R_WT=np.tile(np.eye(3), (2, 1, 1)),
                phase=np.array(["approach", "insert"]), t_insert_end_s=1.0, duration_s=1.0, ok=True, reason="")


class SlowPlanner:
    """Takes ``delay_s`` of wall time per plan, or waits for ``release`` when given; counts its calls."""

    def __init__(self, delay_s=0.0, release: threading.Event | None = None):
        self.delay_s, self.release, self.calls = delay_s, release, []

    def plan_clip(self, q, X_WT, scene_query=None, *, vessel, index):
        if self.release is not None:
            self.release.wait(10.0)
        time.sleep(self.delay_s)
        self.calls.append(("clip", threading.current_thread().name))
        return make_plan(f"clip-{vessel}-{index}-{len(self.calls)}", vessel, index)

    def plan_retract(self, q, scene_query=None, *, vessel, index):
        self.calls.append(("retract", threading.current_thread().name))
        if vessel == "boom":
            raise RuntimeError("planner crashed")
        return make_plan(f"retract-{vessel}-{index}-{len(self.calls)}", vessel, index)


def request(rid=1, kind="clip", vessel="cystic_duct"):
    return PlanRequest(rid, kind, np.zeros(7), vessel, 0, X_WT=RigidTransform() if kind == "clip" else None)


def test_the_worker_plans_each_request_once_in_its_own_thread():
    planner = SlowPlanner()
    worker = PlanningWorker(planner)
    r = request()
    worker.submit(r)
    worker.submit(r)                                      # the same request again: not planned twice
    first = worker.result(r, wait=True)
    assert worker.result(r, wait=True) is first and first.request_id == 1 and first.error == ""
    assert first.plan.plan_id == "clip-cystic_duct-0-1"
    assert planner.calls == [("clip", planner.calls[0][1])] and planner.calls[0][1].startswith("lapclip-planner")
    worker.close()


def test_a_planner_exception_becomes_the_result_error():
    result = run_request(SlowPlanner(), None, request(7, "retract", vessel="boom"))
    assert result.request_id == 7 and result.plan is None and result.error == "RuntimeError: planner crashed"
    assert "unknown plan request kind" in run_request(SlowPlanner(), None, request(8, "wiggle")).error


def test_polling_returns_nothing_until_the_plan_is_ready():
    release = threading.Event()
    worker = PlanningWorker(SlowPlanner(release=release))
    r = request()
    worker.submit(r)
    assert worker.result(r, wait=False) is None
    release.set()
    assert worker.result(r, wait=True).plan is not None
    assert worker.result(r, wait=False).plan is not None


def localization(capture_id):
    p = np.array([0.6, 0.0, 0.04])
    targets = [ClipTarget(vessel=v, index=i, fraction=0.5, p_W=p, X_WT=RigidTransform(p), found=True)
               for v in ("cystic_duct", "cystic_artery") for i in range(3)]
    return Localization(targets=targets, capture_id=capture_id)


def run_gate(planner, wait_for_plans, steps):
    gate = OperatorGate(ScriptedOperator(OperatorConfig(max_clips=1)), planner, clips=[("cystic_duct", 0)],
                        wait_for_plans=wait_for_plans)
    sim = Simulator(gate)
    ctx = sim.get_mutable_context()
    gate.GetInputPort("panda.state_estimated").FixValue(ctx, np.zeros(14))
    gate.GetInputPort("controller_status").FixValue(ctx, ControllerStatus())
    gate.GetInputPort("localization").FixValue(ctx, localization(0))
    trace = []
    for k in range(steps):
        sim.AdvanceTo(0.01 * (k + 1) + 1e-9)
        plan = gate.GetOutputPort("plan").Eval(ctx)
        trace.append((gate.GetOutputPort("status").Eval(ctx).split()[0], plan.plan_id if plan else None))
    return gate, ctx, trace


def test_in_simulation_a_slow_planner_changes_nothing_but_wall_time():
    """wait_for_plans: the plan enters at the update after its request however long planning takes."""
    _, _, fast = run_gate(SlowPlanner(), True, 8)
    _, _, slow = run_gate(SlowPlanner(delay_s=0.3), True, 8)
    assert slow == fast
    assert ("planning", None) in fast and fast[-1][1] == "clip-cystic_duct-0-1"


def test_on_the_real_arm_the_gate_runs_on_while_the_planner_works():
    release = threading.Event()
    planner = SlowPlanner(release=release)
    gate, ctx, trace = run_gate(planner, False, 10)
    assert trace[-1] == ("planning", None) and planner.calls == []        # ten updates, no plan, no block
    release.set()
    gate.worker.result(gate.GetMyContextFromRoot(ctx).get_abstract_state(0).get_value().pending, wait=True)
    sim = Simulator(gate, ctx)
    sim.AdvanceTo(ctx.get_time() + 0.02)
    assert gate.GetOutputPort("plan").Eval(ctx).plan_id == "clip-cystic_duct-0-1"
