"""The RcmController's ``hold`` input (the software STOP): obeyed before anything else, within one period: the
command brakes to rest at the acceleration limits and holds there."""

import numpy as np
import pytest
from pydrake.common.value import AbstractValue
from pydrake.systems.analysis import Simulator
from pydrake.systems.framework import DiagramBuilder, LeafSystem
from pydrake.systems.primitives import ConstantValueSource

from lapclip.diagrams.experiments.bench_rcm import bench_trocar, clip_pose_through_trocar
from lapclip.models.robot import Q_HOME, MakePandaPlant, PandaLimits
from lapclip.systems.operator.stop import StopSwitch
from lapclip.systems.operator.stop_source import StopSource
from lapclip.systems.rcm.brake import BRAKE_ACCELERATION_FRACTION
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


def _brake_time(v):
    return float(np.max(np.abs(v) / (BRAKE_ACCELERATION_FRACTION * PandaLimits().a_max)))


def test_hold_brakes_the_command_to_rest_at_once_and_keeps_it(plant, plan):
    tracker, m = _executing(plant, plan)
    q0, v0 = m.q_cmd.copy(), m.v_cmd.copy()
    assert np.max(np.abs(v0)) > 1e-3                           # moving
    lagged = m.q_cmd - 2e-4  # the arm lags the command while it moves
    tracker.step(m, 0.3, _x(lagged, np.full(7, 0.1)), plan, True, "page:1@127.0.0.1")
    st = m.status()
    assert st.mode == STOPPED and st.holding and st.reason == "stopped by page:1@127.0.0.1"
    # In this one period the command slows down along its own direction (from the last command: the arm
    # follows it), and from then on at the acceleration limits until it rests.
    step = (m.q_cmd - q0) / DT
    assert np.max(np.abs(step)) < np.max(np.abs(v0))
    np.testing.assert_allclose(step * np.max(np.abs(v0)), v0 * np.max(np.abs(step)), atol=1e-12)
    n_rest = int(np.ceil(_brake_time(v0) / DT)) + 1
    for k in range(1, n_rest + 50):  # the arm coasts a little: the command stays where the brake ends
        tracker.step(m, 0.3 + k * DT, _x(lagged + 1e-5 * k), plan, True, "page:1@127.0.0.1")
        if k == n_rest:
            q_rest = m.q_cmd.copy()
    np.testing.assert_array_equal(m.q_cmd, q_rest)
    assert np.all(np.abs(q_rest - q0) <= np.abs(v0) * (0.5 * _brake_time(v0) + DT))   # v t_rest / 2 on
    # Released with the same plan still on the input: it never resumes (a new plan id is needed).
    tracker.step(m, 0.4, _x(q_rest), plan)
    assert m.mode == HOLD and "released" in m.reason
    np.testing.assert_array_equal(m.q_cmd, q_rest)
    tracker.step(m, 0.401, _x(q_rest), plan)
    assert m.mode == HOLD
    np.testing.assert_array_equal(m.q_cmd, q_rest)


def test_hold_far_from_the_command_starts_from_the_measured_position(plant, plan):
    tracker, m = _executing(plant, plan)
    pushed = m.q_cmd + 0.05   # the arm is not where the command says: hold where it is
    tracker.step(m, 0.3, _x(pushed), plan, True, "test")
    np.testing.assert_array_equal(m.q_cmd, pushed)
    tracker.step(m, 0.301, _x(pushed), plan, True, "test")
    np.testing.assert_array_equal(m.q_cmd, pushed)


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
    """An ideal arm: at each step (simultaneous with the controller's) it reaches the command it reads."""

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
    q0 = np.array(ctrl.GetOutputPort("panda.position").Eval(ctx))  # the command at the press
    assert np.max(np.abs(x[7:])) > 1e-3                            # the arm is moving
    v_before = np.max(np.abs(x[7:]))
    sim.AdvanceTo(0.4 + DT)                                        # one control period
    st = ctrl.GetOutputPort("status").Eval(ctx)
    assert st.mode == STOPPED and st.reason == "stopped by test"
    q1 = np.array(ctrl.GetOutputPort("panda.position").Eval(ctx))
    assert np.max(np.abs(q1 - q0)) / DT < v_before                  # already slower than before the press
    sim.AdvanceTo(0.4 + 0.05)                                      # at rest within 50 ms, and held
    q_rest = np.array(ctrl.GetOutputPort("panda.position").Eval(ctx))
    sim.AdvanceTo(0.6)
    np.testing.assert_array_equal(ctrl.GetOutputPort("panda.position").Eval(ctx), q_rest)
    np.testing.assert_allclose(arm.get_output_port().Eval(arm_ctx)[7:], 0.0, atol=1e-12)  # at rest
    assert np.max(np.abs(q_rest - q0)) < 0.05 * v_before            # near where STOP found it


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


def test_brake_step_slows_every_joint_together_at_the_limiting_joints_limit():
    from lapclip.systems.rcm.brake import brake_step

    a = np.array([10.0, 5.0, 10.0, 10.0, 10.0, 10.0, 10.0])
    v0 = np.array([0.1, 0.2, 0.0, -0.05, 0.0, 0.0, 0.0])       # joint 2 limits: 0.2 / 5 = 40 ms to rest
    q, v, vs = np.zeros(7), v0.copy(), []
    for _ in range(60):
        q, v = brake_step(q, v, a, DT)
        vs.append(v)
    vs = np.array(vs)
    assert np.all(vs[39:] == 0.0) and np.any(vs[38] != 0.0)                # at rest after 40 periods
    np.testing.assert_allclose(np.diff(vs[:39, 1]), -5.0 * DT, atol=1e-12)   # the limit, at the limiting joint
    np.testing.assert_allclose(vs[:39] / vs[:39, 1:2], np.tile(v0 / v0[1], (39, 1)), atol=1e-12)  # together
    np.testing.assert_allclose(q, v0 * 0.5 * 0.04, atol=v0.max() * DT)      # v t_rest / 2 on
