"""The RcmController's ``hold`` input (the software STOP): obeyed before anything else, within one period."""

import numpy as np
import pytest
from pydrake.common.value import AbstractValue
from pydrake.systems.analysis import Simulator
from pydrake.systems.framework import DiagramBuilder, LeafSystem
from pydrake.systems.primitives import ConstantValueSource

from lapclip.diagrams.experiments.bench_rcm import bench_trocar, clip_pose_through_trocar
from lapclip.models.robot import Q_HOME, MakePandaPlant
from lapclip.systems.operator.stop import StopSwitch
from lapclip.systems.operator.stop_source import StopSource
from lapclip.systems.rcm.controller import EXECUTING, HOLD, STOPPED, ControllerMemory, RcmController, RcmTracker
from lapclip.systems.rcm.planner import ClipPlanner

DT = 1e-3
X_WR = bench_trocar()


@pytest.fixture(scope="module")
def plant():
    return MakePandaPlant()[0]


@pytest.fixture(scope="module")
def plan(plant):
    planner = ClipPlanner(plant, X_WR)
    for normal in ([0.0, 1.0, 0.0], [1.0, 0.0, 0.0]):
        p = planner.plan_clip(Q_HOME, clip_pose_through_trocar(np.array([0.60, 0.02, 0.04]), np.array(normal), X_WR),
                              vessel="cystic_duct", index=1)
        if p.ok:
            return p
    pytest.fail(p.reason)


def _x(q, v=None):
    return np.concatenate((q, np.zeros(7) if v is None else v))


def _executing(plant, plan, n=300):
    tracker = RcmTracker(plant, X_WR.translation())
    m = ControllerMemory()
    for k in range(n):
        tracker.step(m, k * DT, _x(m.q_cmd if m.initialized else Q_HOME), plan)
    assert m.mode == EXECUTING
    return tracker, m


def test_hold_latches_the_measured_position_at_once_and_keeps_it(plant, plan):
    tracker, m = _executing(plant, plan)
    lagged = m.q_cmd - 2e-4  # the arm lags the command while it moves
    tracker.step(m, 0.3, _x(lagged, np.full(7, 0.1)), plan, True, "page:1@127.0.0.1")
    np.testing.assert_array_equal(m.q_cmd, lagged)           # the measured position, in this one period
    st = m.status()
    assert st.mode == STOPPED and st.holding and st.reason == "stopped by page:1@127.0.0.1"
    for k in range(1, 50):  # the arm coasts a little: the command stays where STOP found it
        tracker.step(m, 0.3 + k * DT, _x(lagged + 1e-5 * k), plan, True, "page:1@127.0.0.1")
    np.testing.assert_array_equal(m.q_cmd, lagged)
    # Released with the same plan still on the input: it never resumes (a new plan id is needed).
    tracker.step(m, 0.35, _x(lagged), plan)
    assert m.mode == HOLD and "released" in m.reason
    np.testing.assert_array_equal(m.q_cmd, lagged)
    tracker.step(m, 0.351, _x(lagged), plan)
    assert m.mode == HOLD
    np.testing.assert_array_equal(m.q_cmd, lagged)


def test_hold_comes_before_a_new_plan_and_before_faults(plant, plan):
    tracker = RcmTracker(plant, X_WR.translation())
    m = ControllerMemory()
    tracker.step(m, 0.0, _x(Q_HOME), plan, True, "test")     # a plan waiting on the input is not started
    assert m.mode == STOPPED and m.plan is None
    np.testing.assert_array_equal(m.q_cmd, Q_HOME)
    bad = _x(Q_HOME)
    bad[0] = np.nan                                          # no finite measurement: the last command holds
    tracker.step(m, 0.001, bad, plan, True, "test")
    assert m.mode == STOPPED
    np.testing.assert_array_equal(m.q_cmd, Q_HOME)
    tracker.step(m, 0.002, _x(Q_HOME), plan)                 # released: the (new) plan starts from here
    tracker.step(m, 0.003, _x(Q_HOME), plan)
    assert m.mode == EXECUTING and m.plan_id == plan.plan_id


class _Follower(LeafSystem):
    """An ideal arm: the measured position is the last command (1 ms late)."""

    def __init__(self, q0):
        super().__init__()
        self._u = self.DeclareVectorInputPort("panda.position", 7)
        self._x = self.DeclareDiscreteState(_x(q0))
        self.DeclareStateOutputPort("panda.state_estimated", self._x)
        self.DeclarePeriodicDiscreteUpdateEvent(DT, 0.0, self._update)

    def _update(self, context, discrete_state):
        q = context.get_discrete_state(self._x).get_value()[:7]
        u = self._u.Eval(context)
        discrete_state.set_value(self._x, np.concatenate((u, (u - q) / DT)))


def test_a_press_holds_the_diagram_within_one_control_period(plant, plan):
    switch = StopSwitch()
    b = DiagramBuilder()
    ctrl = b.AddSystem(RcmController(MakePandaPlant()[0], X_WR.translation()))
    arm = b.AddSystem(_Follower(Q_HOME))
    stop = b.AddSystem(StopSource(switch))
    src = b.AddSystem(ConstantValueSource(AbstractValue.Make(plan)))
    b.Connect(ctrl.GetOutputPort("panda.position"), arm.get_input_port())
    b.Connect(arm.get_output_port(), ctrl.GetInputPort("panda.state_estimated"))
    b.Connect(src.get_output_port(), ctrl.GetInputPort("plan"))
    b.Connect(stop.GetOutputPort("hold"), ctrl.GetInputPort("hold"))
    b.Connect(stop.GetOutputPort("by"), ctrl.GetInputPort("hold_by"))
    diagram = b.Build()
    sim = Simulator(diagram)
    root = sim.get_mutable_context()
    ctx, arm_ctx = ctrl.GetMyContextFromRoot(root), arm.GetMyContextFromRoot(root)
    sim.AdvanceTo(0.4)
    assert ctrl.GetOutputPort("status").Eval(ctx).mode == EXECUTING
    switch.press("test")
    x = np.array(arm.get_output_port().Eval(arm_ctx))
    measured = x[:7]                                               # what the next control step reads
    assert np.max(np.abs(x[7:])) > 1e-3                            # the arm is moving
    sim.AdvanceTo(0.4 + DT)                                        # one control period
    st = ctrl.GetOutputPort("status").Eval(ctx)
    assert st.mode == STOPPED and st.reason == "stopped by test"
    np.testing.assert_array_equal(ctrl.GetOutputPort("panda.position").Eval(ctx), measured)
    sim.AdvanceTo(0.6)
    np.testing.assert_array_equal(ctrl.GetOutputPort("panda.position").Eval(ctx), measured)
    np.testing.assert_allclose(arm.get_output_port().Eval(arm_ctx)[7:], 0.0, atol=1e-12)  # at rest


def test_unconnected_hold_is_false(plant):
    ctrl = RcmController(MakePandaPlant()[0], X_WR.translation())
    ctx = ctrl.CreateDefaultContext()
    ctrl.GetInputPort("panda.state_estimated").FixValue(ctx, _x(Q_HOME))
    sim = Simulator(ctrl, ctx)
    sim.AdvanceTo(0.005)
    assert ctrl.GetOutputPort("status").Eval(ctx).mode == "idle"
    ctrl.GetInputPort("hold").FixValue(ctx, AbstractValue.Make(True))
    sim.AdvanceTo(0.01)
    st = ctrl.GetOutputPort("status").Eval(ctx)
    assert st.mode == STOPPED and st.reason == "stopped by ?"
