"""The RCM controller's tracking step in C++ (rcm/native_step.py, systems/native/tracker_kernels.cpp) against
the Python path (Drake's kinematics, numpy, OSQP): the same command from the same memory, step by step (OSQP
run to a tight tolerance, so both are the QP's exact solution), with and without active joint bounds; the
same executed plan; and the Python path taking over a step the native QP hands back."""

import copy
import dataclasses
from types import SimpleNamespace

import numpy as np
import pytest
from native_build import native_kernels_or_skip

from lapclip.models.robot import Q_HOME, MakePandaPlant, PandaLimits
from lapclip.systems.rcm.config import ControllerConfig
from lapclip.systems.rcm.controller import DONE, EXECUTING, ControllerMemory, RcmTracker
from lapclip.systems.rcm.native_step import NEEDS_OSQP
from lapclip.systems.rcm.planner import ClipPlanner

P_WR = np.array([0.45, 0.0, 0.32])


@pytest.fixture(scope="module")
def plan():
    native_kernels_or_skip()
    from lapclip.diagrams.experiments.bench_rcm import bench_trocar, typical_targets

    X_WR = bench_trocar()
    target = typical_targets()[1][1]    # a tip pose X_WT (RigidTransform)
    p = ClipPlanner(MakePandaPlant()[0], X_WR).plan_clip(Q_HOME, target)
    assert p.ok, p.reason
    return p, X_WR.translation()


def _tight(config: ControllerConfig) -> ControllerConfig:
    return dataclasses.replace(config, qp=dataclasses.replace(config.qp, eps_abs=1e-12, eps_rel=1e-12,
                                                              max_iter=200000))


def _pair(p_WR, limits=None):
    native = RcmTracker(MakePandaPlant()[0], p_WR, limits=limits)
    python = RcmTracker(MakePandaPlant()[0], p_WR, _tight(ControllerConfig()), limits=limits, native=False)
    assert native._native is not None and python._native is None
    return native, python


def _compare_steps(native, python, plan, every=97):
    """Drive the native tracker through the plan; every ``every`` steps the Python tracker steps from a copy
    of the same memory and state, and both commands must agree. Returns the number of comparisons."""
    m = ControllerMemory()
    P = native.config.period_s
    x = np.concatenate((plan.q[0], np.zeros(7)))
    compared = 0
    for k in range(int(plan.duration_s / P) + 200):
        before = copy.deepcopy(m)
        native.step(m, k * P, x, plan)
        if k % every == 0 and before.mode == EXECUTING:
            ref = python.step(copy.deepcopy(before), k * P, x, plan)
            assert ref.mode == m.mode and ref.phase == m.phase and ref.solver == m.solver == "solved"
            np.testing.assert_allclose(m.v_cmd, ref.v_cmd, atol=2e-7)
            np.testing.assert_allclose(m.q_cmd, ref.q_cmd, atol=1e-9)
            for name in ("tracking_error_m", "tracking_error_rad", "rcm_error_m", "rcm_error_measured_m"):
                assert getattr(m, name) == pytest.approx(getattr(ref, name), rel=1e-7, abs=1e-12), name
            compared += 1
        if m.mode == DONE:
            break
        # The arm lags the command a little (a measured state that is not the command itself).
        x = np.concatenate((m.q_cmd - 0.3 * P * m.v_cmd, m.v_cmd))
    assert m.mode == DONE, m.reason
    return compared


def test_native_step_is_the_qps_solution_along_a_plan(plan):
    p, p_WR = plan
    native, python = _pair(p_WR)
    assert _compare_steps(native, python, p) > 50


def test_native_step_with_speed_bounds_active(plan):
    """Speed limits 6 % of the Panda's (the plan moves at up to 11 %): the box constraints bind on many steps."""
    p, p_WR = plan
    lim = PandaLimits()
    slow = SimpleNamespace(q_min=lim.q_min, q_max=lim.q_max, v_max=0.06 * lim.v_max, a_max=lim.a_max)
    native, python = _pair(p_WR, slow)
    m = ControllerMemory()
    P = native.config.period_s
    x = np.concatenate((p.q[0], np.zeros(7)))
    active = compared = 0
    for k in range(int(p.duration_s / P)):
        before = copy.deepcopy(m)
        native.step(m, k * P, x, p)
        if before.mode == EXECUTING:
            at_bound = np.isclose(np.abs(m.v_cmd), slow.v_max, rtol=0, atol=1e-12)
            if at_bound.any() and compared < 40:
                ref = python.step(copy.deepcopy(before), k * P, x, p)
                np.testing.assert_allclose(m.v_cmd, ref.v_cmd, atol=2e-7)
                compared += 1
            active += bool(at_bound.any())
        x = np.concatenate((m.q_cmd, m.v_cmd))
    assert compared == 40 and active > 100


def test_both_paths_execute_the_plan_to_the_same_tip_pose(plan):
    """Default tolerances both: the same end (done, the same tip pose to a micrometre, RCM kept)."""
    p, p_WR = plan
    ends = []
    for native in (True, False):
        tr = RcmTracker(MakePandaPlant()[0], p_WR, native=native)
        m = ControllerMemory()
        x = np.concatenate((p.q[0], np.zeros(7)))
        worst = 0.0
        for k in range(int(p.duration_s / tr.config.period_s) + 600):
            tr.step(m, k * tr.config.period_s, x, p)
            worst = max(worst, m.rcm_error_m)
            x = np.concatenate((m.q_cmd, m.v_cmd))
        assert m.mode == DONE, m.reason
        R, p_T, rcm = tr.kin.tip_and_rcm(m.q_cmd)
        ends.append((R, p_T, worst))
    np.testing.assert_allclose(ends[0][1], ends[1][1], atol=1e-6)
    np.testing.assert_allclose(ends[0][0], ends[1][0], atol=1e-5)
    assert max(ends[0][2], ends[1][2]) < 1e-5


def test_a_step_the_native_qp_hands_back_is_the_python_step(plan):
    p, p_WR = plan
    tr = RcmTracker(MakePandaPlant()[0], p_WR)
    ref = RcmTracker(MakePandaPlant()[0], p_WR, native=False)
    native = tr._native
    calls = []

    def hand_back(*args):
        out = native(*args)
        calls.append(out[0])
        return (NEEDS_OSQP,) + tuple(out[1:])

    tr._native = hand_back
    m, mr = ControllerMemory(), ControllerMemory()
    x = np.concatenate((p.q[0], np.zeros(7)))
    for k in range(300):
        tr.step(m, k * 1e-3, x, p)
        ref.step(mr, k * 1e-3, x, p)
        x = np.concatenate((m.q_cmd, m.v_cmd))
    assert len(calls) == 300 and m.mode == mr.mode == EXECUTING
    np.testing.assert_array_equal(m.q_cmd, mr.q_cmd)
    assert m.solver == mr.solver == "solved"


def test_an_rcm_error_above_the_limit_holds_as_the_python_path_does(plan):
    p, p_WR = plan
    for native in (True, False):
        tr = RcmTracker(MakePandaPlant()[0], p_WR + np.array([0.0, 0.004, 0.0]), native=native)
        m = ControllerMemory()
        tr.step(m, 0.0, np.concatenate((p.q[0], np.zeros(7))), p)
        assert m.mode == "fault" and m.reason.startswith("RCM error 4.")
        assert m.rcm_error_m > tr.config.max_rcm_error_m


def _same_memory(a: ControllerMemory, b: ControllerMemory) -> None:
    for f in dataclasses.fields(ControllerMemory):
        va, vb = getattr(a, f.name), getattr(b, f.name)
        if isinstance(va, np.ndarray):
            np.testing.assert_array_equal(va, vb, err_msg=f.name)
        elif isinstance(va, float) and np.isnan(va):
            assert np.isnan(vb), f.name
        else:
            assert va == vb or va is vb, (f.name, va, vb)


def test_the_leaf_systems_one_call_step_is_the_trackers_step(plan):
    """RcmController's executing steps in one C++ call on its memory vector (RcmController._fast_step) leave
    exactly the memory RcmTracker.step leaves, field by field: along a plan followed with a lag, with the
    measured state repeated (stale counting), and a jump shortly before the plan's end (handed to the
    tracker's path, which faults and holds)."""
    from pydrake.common.value import AbstractValue

    from lapclip.systems.rcm.controller import RcmController

    p, p_WR = plan
    ctrl = RcmController(MakePandaPlant()[0], p_WR)
    tracker = RcmTracker(MakePandaPlant()[0], p_WR)
    fast = []
    executor = ctrl._fast.executor

    def counting(table):
        step = executor(table)

        def counted(*args):
            fast.append(step(*args))
            return fast[-1]
        return counted

    ctrl._fast.executor = counting
    ctx = ctrl.CreateDefaultContext()
    x = np.concatenate((p.q[0], np.zeros(7)))
    state_port = ctrl.GetInputPort("panda.state_estimated")
    state_port.FixValue(ctx, x)
    ctrl.GetInputPort("plan").FixValue(ctx, AbstractValue.Make(p))
    ctrl.GetInputPort("hold").FixValue(ctx, AbstractValue.Make(False))
    ctrl.ExecuteInitializationEvents(ctx)
    m = ControllerMemory()
    tracker.step(m, 0.0, x, None)   # what initialization latches: the measured q
    m.mode, m.solver = "idle", "not run"
    P = tracker.config.period_s
    n = int(p.duration_s / P) + 50
    for k in range(n):
        t = k * P
        if k in (40, 41, 42):
            pass                                    # the same measurement three times: stale counting
        elif k == n - 60:
            x = x.copy()
            x[3] += 0.2                             # a jump: the tracker faults
        else:
            x = np.concatenate((m.q_cmd - 1e-5, m.v_cmd))
        ctx.SetTime(t)
        state_port.FixValue(ctx, x)
        ctx.SetDiscreteState(ctrl.EvalUniquePeriodicDiscreteUpdate(ctx))
        tracker.step(m, t, x, p)
        _same_memory(ctrl.memory(ctx), m)
    assert fast.count(0) > 0.9 * n and 1 in fast
    assert m.mode == "fault" and "jumped" in m.reason
    assert ctrl.GetOutputPort("status").Eval(ctx) == m.status()
