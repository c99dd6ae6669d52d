"""RcmController: plan acceptance, tracking, hold-on-failure, and a simulated approach/align/insert."""

import dataclasses

import numpy as np
import pytest
from pydrake.common.value import AbstractValue
from pydrake.systems.analysis import Simulator
from pydrake.systems.framework import DiagramBuilder, LeafSystem
from pydrake.systems.primitives import ConstantValueSource

from lapclip.diagrams.experiments.bench_rcm import bench_trocar, clip_pose_through_trocar
from lapclip.models.robot import Q_HOME, MakePandaPlant, PandaLimits
from lapclip.systems.rcm.brake import BRAKE_ACCELERATION_FRACTION
from lapclip.systems.rcm.controller import (
    DONE,
    EXECUTING,
    FAULT,
    HOLD,
    IDLE,
    ControllerMemory,
    RcmController,
    RcmTracker,
)
from lapclip.systems.rcm.kinematics import RcmKinematics
from lapclip.systems.rcm.plan_table import plan_reference
from lapclip.systems.rcm.planner import ClipPlanner
from lapclip.systems.types import ControllerStatus

LIM = PandaLimits()
DT = 1e-3
X_WR = bench_trocar()


@pytest.fixture(scope="module")
def plant():
    return MakePandaPlant()[0]


@pytest.fixture(scope="module")
def target_and_plan(plant):
    """A clip at W (0.60, 0.02, 0.04), jaw normal along W y or else W x (whichever Q_HOME reaches in the
    paper's order of motions at the exact spin: an ordinary plan, not one of the planner's fallbacks)."""
    planner = ClipPlanner(plant, X_WR)
    for normal in ([0.0, 1.0, 0.0], [1.0, 0.0, 0.0]):
        T = clip_pose_through_trocar(np.array([0.60, 0.02, 0.04]), np.array(normal), X_WR)
        p = planner.plan_clip(Q_HOME, T, vessel="cystic_duct", index=1)
        if p.ok and str(p.phase[0]) == "approach" and \
                abs(p.X_WT_target.rotation().col(1) @ T.rotation().col(1)) > 1 - 1e-6:
            return T, p
    pytest.fail(p.reason)


@pytest.fixture(scope="module")
def target(target_and_plan):
    return target_and_plan[0]


@pytest.fixture(scope="module")
def plan(target_and_plan):
    return target_and_plan[1]


@pytest.fixture()
def tracker(plant):
    return RcmTracker(plant, X_WR.translation())


def _x(q):
    return np.concatenate((q, np.zeros(7)))


def _run(tracker, m, plan, n, t0=0.0):
    """n steps with an ideal follower (measured = last command; Q_HOME before the first step)."""
    for k in range(n):
        tracker.step(m, t0 + k * DT, _x(m.q_cmd if m.initialized else Q_HOME), plan)
    return m


def test_latches_measured_state_and_idles_without_plan(tracker):
    m = ControllerMemory()
    q = Q_HOME + 0.001
    tracker.step(m, 0.0, _x(q), None)
    assert m.initialized and m.mode == IDLE
    np.testing.assert_array_equal(m.q_cmd, q)
    tracker.step(m, DT, _x(q), None)
    np.testing.assert_array_equal(m.q_cmd, q)          # holds, never commands zeros


def test_plan_reference_interpolates_and_feeds_forward(plan):
    k = len(plan.t_s) // 2
    tau = 0.5 * (plan.t_s[k] + plan.t_s[k + 1])
    q_ref, p_ref, R_ref, V_ff, phase = plan_reference(plan, tau)
    np.testing.assert_allclose(p_ref, 0.5 * (plan.p_WT[k] + plan.p_WT[k + 1]), atol=1e-12)
    np.testing.assert_allclose(q_ref, 0.5 * (plan.q[k] + plan.q[k + 1]), atol=1e-12)
    np.testing.assert_allclose(V_ff[3:], (plan.p_WT[k + 1] - plan.p_WT[k]) / (plan.t_s[k + 1] - plan.t_s[k]))
    assert phase == plan.phase[k]
    q_end, p_end, _, V_end, _ = plan_reference(plan, plan.duration_s + 1.0)
    np.testing.assert_array_equal(p_end, plan.p_WT[-1])
    assert not np.any(V_end)


def test_refuses_unverified_or_misplaced_plans(tracker, plan):
    m = ControllerMemory()
    bad = dataclasses.replace(plan, plan_id="bad", ok=False, reason="RCM error 0.9 mm")
    tracker.step(m, 0.0, _x(Q_HOME), bad)
    assert m.mode == HOLD and "not verified" in m.reason
    st = m.status()
    assert st.holding and st.plan_id == "bad" and st.refused_plan_id == "bad"
    np.testing.assert_array_equal(m.q_cmd, Q_HOME)
    far = dataclasses.replace(plan, plan_id="far")
    m2 = ControllerMemory()
    tracker.step(m2, 0.0, _x(Q_HOME + 0.1), far)
    assert m2.mode == HOLD and "starts" in m2.reason
    # Measured state drifted away from the held command while idle: refuse (no jump at start).
    m4 = ControllerMemory()
    tracker.step(m4, 0.0, _x(Q_HOME + 0.1), None)
    tracker.step(m4, DT, _x(Q_HOME), dataclasses.replace(plan, plan_id="drift"))
    assert m4.mode == HOLD and "held command" in m4.reason
    np.testing.assert_array_equal(m4.q_cmd, Q_HOME + 0.1)
    m3 = ControllerMemory()
    tracker.step(m3, 0.0, _x(Q_HOME), "a string")
    assert m3.mode != EXECUTING and "not a Plan" in m3.reason


def test_executes_with_bounded_steps_and_holds_when_withdrawn(tracker, plan):
    m = ControllerMemory()
    q_prev = Q_HOME.copy()
    max_step = 0.0
    for k in range(1500):
        tracker.step(m, k * DT, _x(m.q_cmd if k else Q_HOME), plan)
        max_step = max(max_step, float(np.max(np.abs(m.q_cmd - q_prev) / LIM.v_max)))
        q_prev = m.q_cmd.copy()
    assert m.mode == EXECUTING and m.plan_id == plan.plan_id
    assert 0.0 < m.progress < 1.0
    assert max_step <= DT * (1 + 1e-9)
    assert m.rcm_error_m < 1e-5 and m.tracking_error_m < 1e-4
    assert m.max_rcm_error_m < 1e-4 and not m.status().holding
    assert np.max(np.abs(m.q_cmd - Q_HOME)) > 0.01    # it moved
    # Withdrawn (plan None): brake to rest at the acceleration limits, then hold there, forever.
    v0 = m.v_cmd.copy()
    t_rest = float(np.max(np.abs(v0) / (BRAKE_ACCELERATION_FRACTION * LIM.a_max)))
    n_brake = int(np.ceil(t_rest / DT)) + 1
    steps = []
    for k in range(n_brake + 20):
        q_before = m.q_cmd.copy()
        tracker.step(m, (1500 + k) * DT, _x(m.q_cmd), None)
        steps.append((m.q_cmd - q_before) / DT)
    assert m.mode == HOLD and "withdrawn" in m.reason
    speed = np.array([np.max(np.abs(v)) for v in steps])
    assert speed[0] <= np.max(np.abs(v0)) and np.all(np.diff(speed) <= 1e-12)      # it only slows down
    accel = np.abs(np.diff(np.array([v0] + steps), axis=0)) / DT
    assert np.all(accel <= LIM.a_max * (1 + 1e-9))                                  # within the limits
    assert np.all(speed[n_brake:] == 0.0) and speed[0] > 0.0                        # at rest within v / a
    for v in steps[:n_brake - 1]:                                                   # along its own direction
        np.testing.assert_allclose(v * np.max(np.abs(v0)), v0 * np.max(np.abs(v)), atol=1e-12)
    q_hold = m.q_cmd.copy()
    tracker.step(m, 1.6 - DT, _x(m.q_cmd), None)
    np.testing.assert_array_equal(m.q_cmd, q_hold)
    # The same plan id is not resumed (a new plan id is needed).
    tracker.step(m, 1.6, _x(m.q_cmd), plan)
    assert m.mode == HOLD


def test_completes_plan_and_reports_done_once(tracker, plan, plant, target):
    m = ControllerMemory()
    n = int((plan.duration_s + 0.3) / DT)
    _run(tracker, m, plan, n)
    assert m.mode == DONE and m.done_plan_id == plan.plan_id
    st = m.status()
    assert st.done and st.done_plan_id == plan.plan_id and st.progress == 1.0
    kin = RcmKinematics(plant, X_WR.translation())
    _, p, rcm = kin.tip_and_rcm(m.q_cmd)
    assert np.linalg.norm(p - target.translation()) <= 0.3e-3
    assert rcm <= 0.5e-3
    q_done = m.q_cmd.copy()
    _run(tracker, m, plan, 20, t0=n * DT)            # the done plan is not executed again
    assert m.mode == DONE
    np.testing.assert_array_equal(m.q_cmd, q_done)


@pytest.mark.parametrize("fault", ["jump", "stale", "solver", "rcm", "nan"])
def test_holds_on_failure(tracker, plan, plant, fault):
    m = ControllerMemory()
    _run(tracker, m, plan, 300)
    assert m.mode == EXECUTING
    q_hold, v_plan = m.q_cmd.copy(), m.v_cmd.copy()
    x = _x(m.q_cmd)
    if fault == "jump":
        x[2] += 0.1
        tracker.step(m, 0.3, x, plan)
        assert "jumped: panda_joint3" in m.reason
    elif fault == "stale":
        # Few stale steps, so the frozen measurement is caught before the moving command is 0.05 rad from it.
        tracker.config = dataclasses.replace(tracker.config, stale_steps=20)
        for k in range(tracker.config.stale_steps + 2):
            tracker.step(m, 0.3 + k * DT, x, plan)      # measured state frozen while commanding
            if m.mode != EXECUTING:
                break
        assert "stale" in m.reason
        q_hold = m.q_cmd.copy()
    elif fault == "solver":
        # OSQP fails: the Python path's QP (the C++ step hands it every step it cannot settle:
        # test_rcm_native_step.py).
        tracker._native = None
        tracker.qp.solve = lambda *a, **k: (None, "primal infeasible")
        tracker.step(m, 0.3, x, plan)
        assert "QP failed (primal infeasible)" in m.reason
    elif fault == "rcm":
        m.q_cmd = m.q_cmd + np.array([0.005, 0, 0, 0, 0, 0, 0])   # shaft pushed off the trocar
        q_hold = m.q_cmd.copy()
        tracker.step(m, 0.3, _x(m.q_cmd), plan)
        assert "RCM error" in m.reason
    else:
        x[0] = np.nan
        tracker.step(m, 0.3, x, plan)
        assert "finite" in m.reason
    assert m.mode == FAULT
    # The hold brakes the command to rest at the acceleration limits, near where it was: v t_rest / 2.
    t_rest = float(np.max(np.abs(v_plan) / (BRAKE_ACCELERATION_FRACTION * LIM.a_max)))
    for k in range(200):
        tracker.step(m, 0.3 + (k + 1) * DT, _x(m.q_cmd), plan)      # stays held with the same plan
    assert m.mode == FAULT and not m.v_cmd.any()
    assert np.all(np.abs(m.q_cmd - q_hold) <= 1.5 * np.abs(v_plan) * (0.5 * t_rest + DT) + 1e-12)
    q_rest = m.q_cmd.copy()
    tracker.step(m, 0.6, _x(m.q_cmd), plan)
    np.testing.assert_array_equal(m.q_cmd, q_rest)


class _Follower(LeafSystem):
    """Ideal position-following arm: the measured state is the last command (1 ms step)."""

    def __init__(self, q0):
        super().__init__()
        self._u = self.DeclareVectorInputPort("panda.position", 7)
        self._x = self.DeclareDiscreteState(np.concatenate((q0, np.zeros(7))))
        self.DeclareStateOutputPort("panda.state_estimated", self._x)
        self.DeclarePeriodicDiscreteUpdateEvent(DT, 0.0, self._update)

    def _update(self, context, discrete_state):
        q = context.get_discrete_state(self._x).get_value()[:7]
        u = self._u.Eval(context)
        discrete_state.set_value(self._x, np.concatenate((u, (u - q) / DT)))


def _diagram(plan, q0, ctrl_plant):
    b = DiagramBuilder()
    ctrl = b.AddNamedSystem("rcm_controller", RcmController(ctrl_plant, X_WR.translation()))
    arm = b.AddSystem(_Follower(q0))
    src = b.AddSystem(ConstantValueSource(AbstractValue.Make(plan)))
    b.Connect(ctrl.GetOutputPort("panda.position"), arm.get_input_port())
    b.Connect(arm.get_output_port(), ctrl.GetInputPort("panda.state_estimated"))
    b.Connect(src.get_output_port(), ctrl.GetInputPort("plan"))
    return b.Build(), ctrl, arm


def test_leaf_system_ports_latch_and_status(plant):
    ctrl = RcmController(MakePandaPlant()[0], X_WR.translation())
    ctx = ctrl.CreateDefaultContext()
    ctrl.GetInputPort("panda.state_estimated").FixValue(ctx, _x(Q_HOME))
    # Initialization latches the measured state before the first periodic step.
    sim = Simulator(ctrl, ctx)
    sim.Initialize()
    np.testing.assert_array_equal(ctrl.GetOutputPort("panda.position").Eval(ctx), Q_HOME)
    sim.AdvanceTo(0.01)        # plan port unconnected = None: idle, holding
    st = ctrl.GetOutputPort("status").Eval(ctx)
    assert isinstance(st, ControllerStatus) and st.mode == IDLE and not st.done
    np.testing.assert_array_equal(ctrl.GetOutputPort("panda.position").Eval(ctx), Q_HOME)
    assert "pydrake_system" in RcmController.__doc__


def test_simulated_approach_align_insert(plan, plant, target):
    """Closed loop in a Simulator: the tip reaches the clip pose within 0.3 mm, the RCM deviation stays
    within 0.5 mm over the whole motion and no joint limit is exceeded."""
    diagram, ctrl, arm = _diagram(plan, Q_HOME, MakePandaPlant()[0])
    sim = Simulator(diagram)
    kin = RcmKinematics(plant, X_WR.translation())
    arm_ctx = arm.GetMyContextFromRoot(sim.get_mutable_context())
    worst = {"rcm": 0.0, "margin": np.inf}

    def monitor(root_context):
        q = arm.get_output_port().Eval(arm_ctx)[:7]
        worst["rcm"] = max(worst["rcm"], kin.tip_and_rcm(q)[2])
        worst["margin"] = min(worst["margin"], float(np.min(np.minimum(q - LIM.q_min, LIM.q_max - q))))
        from pydrake.systems.framework import EventStatus
        return EventStatus.Succeeded()

    sim.set_monitor(monitor)
    sim.AdvanceTo(plan.duration_s + 0.3)
    status = ctrl.GetOutputPort("status").Eval(ctrl.GetMyContextFromRoot(sim.get_context()))
    assert status.done and status.done_plan_id == plan.plan_id, status
    q = arm.get_output_port().Eval(arm_ctx)[:7]
    _, p, _ = kin.tip_and_rcm(q)
    assert np.linalg.norm(p - target.translation()) <= 0.3e-3
    assert worst["rcm"] <= 0.5e-3
    assert worst["margin"] > 0.0


def test_simulated_insert_with_inverse_dynamics_arm(plan, plant, target):
    """Same motion on a dynamic Panda (MultibodyPlant at 1 ms, a soft InverseDynamicsController kp 100, ki 1,
    kd 20, desired velocity by discrete derivative of the command): the figures hold with tracking lag."""
    from pydrake.multibody.plant import MultibodyPlant
    from pydrake.systems.controllers import InverseDynamicsController
    from pydrake.systems.framework import EventStatus
    from pydrake.systems.primitives import StateInterpolatorWithDiscreteDerivative

    from lapclip.models.robot import AddPandaWithTool

    b = DiagramBuilder()
    arm = b.AddSystem(MultibodyPlant(1e-3))
    AddPandaWithTool(arm)
    arm.Finalize()
    idc = b.AddSystem(InverseDynamicsController(MakePandaPlant()[0], [100.0] * 7, [1.0] * 7, [20.0] * 7,
                                                False))
    interp = b.AddSystem(StateInterpolatorWithDiscreteDerivative(7, DT, suppress_initial_transient=True))
    ctrl = b.AddSystem(RcmController(MakePandaPlant()[0], X_WR.translation()))
    src = b.AddSystem(ConstantValueSource(AbstractValue.Make(plan)))
    b.Connect(ctrl.GetOutputPort("panda.position"), interp.get_input_port())
    b.Connect(interp.get_output_port(), idc.get_input_port_desired_state())
    b.Connect(arm.get_state_output_port(), idc.get_input_port_estimated_state())
    b.Connect(idc.get_output_port_control(), arm.get_actuation_input_port())
    b.Connect(arm.get_state_output_port(), ctrl.GetInputPort("panda.state_estimated"))
    b.Connect(src.get_output_port(), ctrl.GetInputPort("plan"))
    diagram = b.Build()
    sim = Simulator(diagram)
    root = sim.get_mutable_context()
    arm_ctx = arm.GetMyContextFromRoot(root)
    arm.SetPositions(arm_ctx, Q_HOME)
    interp.set_initial_position(interp.GetMyContextFromRoot(root), Q_HOME)
    kin = RcmKinematics(plant, X_WR.translation())
    worst = {"rcm": 0.0, "margin": np.inf}

    def monitor(_):
        q = arm.GetPositions(arm_ctx)
        worst["rcm"] = max(worst["rcm"], kin.tip_and_rcm(q)[2])
        worst["margin"] = min(worst["margin"], float(np.min(np.minimum(q - LIM.q_min, LIM.q_max - q))))
        return EventStatus.Succeeded()

    sim.set_monitor(monitor)
    sim.AdvanceTo(plan.duration_s + 0.5)
    status = ctrl.GetOutputPort("status").Eval(ctrl.GetMyContextFromRoot(root))
    assert status.done_plan_id == plan.plan_id, status
    assert 0.0 < status.max_rcm_error_m <= 0.5e-3      # the controller's own measured figure
    _, p, _ = kin.tip_and_rcm(arm.GetPositions(arm_ctx))
    assert np.linalg.norm(p - target.translation()) <= 0.3e-3
    assert worst["rcm"] <= 0.5e-3
    assert worst["margin"] > 0.0


def test_plan_table_matches_plan_reference(plan):
    """The controller's per-plan table (cursor-free bisect, precomputed segment twists) gives the same
    reference as plan_reference at sample times, between them, before the start and past the end."""
    from lapclip.systems.rcm.plan_table import PlanTable

    table = PlanTable(plan)
    rng = np.random.default_rng(0)
    taus = np.concatenate((plan.t_s[:50], rng.uniform(0.0, plan.duration_s, 300),
                           [-0.001, plan.t_s[-1] - 1e-9, plan.t_s[-1], plan.duration_s + 1.0]))
    for tau in taus:
        q_a, p_a, R_a, V_a, ph_a = plan_reference(plan, float(tau))
        q_b, p_b, R_b, V_b, ph_b = table.at(float(tau))
        np.testing.assert_allclose(q_b, q_a, rtol=0, atol=1e-12)
        np.testing.assert_allclose(p_b, p_a, rtol=0, atol=1e-12)
        np.testing.assert_allclose(R_b, R_a, rtol=0, atol=1e-12)
        np.testing.assert_allclose(V_b, V_a, rtol=0, atol=1e-9)
        assert ph_b == ph_a


def test_memory_deepcopy_is_independent(tracker, plan):
    """A copy of the memory (RcmController.memory) shares the immutable plan and owns its arrays."""
    import copy

    m = _run(tracker, ControllerMemory(), plan, 20)
    c = copy.deepcopy(m)
    assert c is not m and c.plan is m.plan and c.status() == m.status()
    assert c.q_cmd is not m.q_cmd and c.q_meas_last is not m.q_meas_last
    c.q_cmd[0] += 1.0
    c.mode = "fault"
    assert m.q_cmd[0] != c.q_cmd[0] and m.mode == EXECUTING


def test_leaf_system_position_mirrors_memory(plan):
    """panda.position (a discrete-state mirror of q_cmd) equals the memory's q_cmd at every step."""
    diagram, ctrl, arm = _diagram(plan, Q_HOME, MakePandaPlant()[0])
    sim = Simulator(diagram)
    ctx = ctrl.GetMyContextFromRoot(sim.get_mutable_context())
    sim.Initialize()
    for k in range(1, 40):
        sim.AdvanceTo(k * 0.0125)
        m = ctrl.memory(ctx)
        np.testing.assert_array_equal(ctrl.GetOutputPort("panda.position").Eval(ctx), m.q_cmd)
    assert m.mode == EXECUTING and np.max(np.abs(m.q_cmd - Q_HOME)) > 0.0


def test_rotation_error_branches_and_float_variant():
    """rotation_error (and the controller's float variant) inverts exp on generic, small and near-pi
    rotations."""
    from lapclip.systems.rcm.kinematics import rotation_error, rotation_error_floats
    from lapclip.systems.rcm.plan_table import _exp_so3

    rng = np.random.default_rng(5)
    R_A = _exp_so3(np.array([0.3, -1.1, 0.4]))
    for angle in (0.7, 2.5, 1e-4, 1e-9, np.pi - 1e-7, np.pi):
        axis = rng.normal(size=3)
        w = axis / np.linalg.norm(axis) * angle
        R_D = _exp_so3(w) @ R_A
        e = rotation_error(R_A, R_D)
        np.testing.assert_allclose(_exp_so3(e) @ R_A, R_D, atol=1e-9)
        np.testing.assert_allclose(rotation_error_floats(R_A, R_D), e, rtol=0, atol=1e-15)
        if angle < 3.0:
            np.testing.assert_allclose(e, w, atol=1e-9)
