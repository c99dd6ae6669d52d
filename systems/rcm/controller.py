"""RcmController: executes approved clip plans at 1 kHz with the RCM diff-IK QP.

The pure logic is :class:`RcmTracker` (``step(memory, t, x, plan)``), unit-tested without a Simulator;
:class:`RcmController` is the LeafSystem shell around it. Its ``status`` output is a
:class:`lapclip.systems.types.ControllerStatus` (docs/architecture.md, "Values on ports"), read by the
operator gate and the clip evaluator by attribute.
"""

from __future__ import annotations

import logging
import math

import numpy as np
from pydrake.common.value import AbstractValue
from pydrake.systems.framework import LeafSystem

from lapclip.systems.ports import eval_or
from lapclip.systems.rcm import memory
from lapclip.systems.rcm.brake import BRAKE_ACCELERATION_FRACTION, brake_step
from lapclip.systems.rcm.config import ControllerConfig
from lapclip.systems.rcm.kinematics import RcmKinematics, rotation_error_floats
from lapclip.systems.rcm.memory import DONE, EXECUTING, FAULT, HOLD, IDLE, STOPPED, ControllerMemory, MemoryCodec
from lapclip.systems.rcm.native_step import NEEDS_OSQP, RCM_TOO_LARGE, NativeTrackStep
from lapclip.systems.rcm.plan_table import PlanTable
from lapclip.systems.rcm.qp import RcmQp
from lapclip.systems.types import ControllerStatus, Plan

log = logging.getLogger(__name__)

# STOP brakes from the last command when the measured position is this close to it (rad, each joint).
STOP_LATCH_TOLERANCE_RAD = 0.01


class RcmTracker:
    """Pure controller logic: one 1 kHz step of plan execution with the RCM QP.

    Args:
        plant: the controller's own finalized Panda + tool MultibodyPlant.
        p_WR: (3,) trocar point in W (m).
        config: ControllerConfig.
        limits: PandaLimits-like (q_min, q_max, v_max arrays).
        native: take the C++ tracking step where the kernels are built (rcm/native_step.py); False: always
            the Python path (Drake's kinematics, numpy, OSQP).
    """

    def __init__(self, plant, p_WR, config: ControllerConfig | None = None, limits=None, native: bool = True):
        if limits is None:
            from lapclip.models.robot import PandaLimits
            limits = PandaLimits()
        self.config = c = config or ControllerConfig()
        self.limits = limits
        self.kin = RcmKinematics(plant, p_WR)
        self.v_max = np.asarray(limits.v_max, float)
        self._neg_v_max = -self.v_max
        self._a_brake = BRAKE_ACCELERATION_FRACTION * np.asarray(limits.a_max, float)
        self._tables: dict[int, PlanTable] = {}
        q = c.qp
        self.qp = RcmQp(limits.q_min, limits.q_max, limits.v_max, dt=c.period_s, task_weight=q.task_weight,
                        eps=q.eps, centring_weight=q.centring_weight, centring_gain=q.centring_gain,
                        rcm_gain=q.rcm_gain, eps_abs=q.eps_abs, eps_rel=q.eps_rel, max_iter=q.max_iter)
        # The tracking step in C++ where the kernels are built (native_step.py); the Python path below
        # computes the same (the QP to OSQP's tolerance) and takes over where the native QP does not settle.
        self._native = NativeTrackStep.make(plant, self.kin, self.qp) if native else None

    # -------------------------------------------------------------------------------------------------
    def _brake(self, m: ControllerMemory) -> None:
        """Every hold starts as a brake: the command comes to rest at the acceleration limits (brake.py)."""
        if m.v_cmd.any():
            m.q_cmd, m.v_cmd = brake_step(m.q_cmd, m.v_cmd, self._a_brake, self.config.period_s)

    def _hold(self, m: ControllerMemory, mode: str, reason: str) -> ControllerMemory:
        if m.mode == EXECUTING or mode == FAULT:
            log.warning("RcmController holds: %s", reason)
        if m.mode == EXECUTING:
            self._brake(m)
        m.mode = mode
        m.reason = reason
        return m

    def _accept(self, m: ControllerMemory, t: float, q_meas: np.ndarray, plan) -> ControllerMemory:
        """Start ``plan`` if it may be executed, else record why not."""
        if not isinstance(plan, Plan):
            m.refused_plan_id = "?"
            return self._hold(m, m.mode if m.mode != EXECUTING else HOLD,
                              f"plan input is a {type(plan).__name__}, not a Plan")
        why = ""
        if not plan.ok:
            why = f"plan {plan.plan_id} is not verified: {plan.reason}"
        elif len(plan.t_s) < 2 or plan.q.shape != (len(plan.t_s), 7):
            why = f"plan {plan.plan_id} has no trajectory"
        elif not np.all(np.isfinite(plan.q)):
            why = f"plan {plan.plan_id} has NaN joint positions"
        else:
            tol = self.config.max_plan_start_deviation_rad
            dev = float(np.max(np.abs(plan.q[0] - q_meas)))
            held = float(np.max(np.abs(q_meas - m.q_cmd)))
            if dev > tol:
                why = (f"plan {plan.plan_id} starts {np.degrees(dev):.1f} deg from the measured "
                       f"configuration (max {np.degrees(tol):.1f} deg)")
            elif held > tol:
                why = (f"measured state is {np.degrees(held):.1f} deg from the held command: not starting "
                       f"plan {plan.plan_id}")
        if why:
            # Refused: hold, and say so for this plan id (the gate watches plan_id + holding).
            m.refused_plan_id = plan.plan_id
            m.plan = None
            m.plan_id = plan.plan_id
            m.phase = ""
            m.progress = 0.0
            log.warning("RcmController refuses: %s", why)
            m.mode = HOLD
            m.reason = why
            return m
        m.plan = plan
        m.plan_id = plan.plan_id
        m.t_start = t
        m.mode = EXECUTING
        m.reason = ""
        m.progress = 0.0
        m.stale_count = 0
        m.max_rcm_error_m = 0.0
        return m

    def step(self, m: ControllerMemory, t: float, x: np.ndarray, plan, hold: bool = False,
             hold_by: str = "") -> ControllerMemory:
        """Advance the memory ``m`` (modified in place and returned) by one period.

        Args:
            m: controller memory.
            t: time (s).
            x: (14,) measured state [q; v].
            plan: the plan input's value: an approved Plan, or None (hold / abort).
            hold: STOP is pressed: obeyed before anything else. From the first step with it the command
                brakes to rest at the joints' acceleration limits (brake.py; from the last command when
                the arm follows it, else from the measured position) and stays there while it holds; any
                running plan ends and is never resumed (a new plan id, planned from where the arm
                stopped, is needed to move again).
            hold_by: who pressed STOP (for the status reason "stopped by <by>").
        """
        c = self.config
        x = np.asarray(x, float)
        if hold:
            return self._stop(m, x, hold_by)
        if m.mode == STOPPED:  # released: an ordinary hold until a new plan comes
            m.mode = HOLD
            m.reason = f"{m.reason}; released: holding until a new plan"
        if m.mode in (HOLD, FAULT):
            self._brake(m)
        if x.shape != (14,) or not np.isfinite(x).all():
            return self._hold(m, FAULT if m.mode == EXECUTING else HOLD,
                              "measured state is not 14 finite numbers: holding")
        q_meas = x[:7]
        if not m.initialized:
            m.q_cmd = q_meas.copy()
            m.initialized = True
        # Stale / jumping measured state (checked against the last command).
        if m.mode == EXECUTING:
            d = np.abs(q_meas - m.q_cmd)
            dev = float(d.max())
            if dev > c.max_tracking_deviation_rad:
                j = int(d.argmax())
                m.q_meas_last = q_meas.copy()
                return self._hold(m, FAULT, f"measured state jumped: panda_joint{j + 1} "
                                            f"{np.degrees(dev):.1f} deg from the command")
            if (q_meas == m.q_meas_last).all():
                m.stale_count += 1
            else:
                m.stale_count = 0
            m.q_meas_last = q_meas.copy()
            if m.stale_count > c.stale_steps:
                return self._hold(m, FAULT, f"measured state stale for {m.stale_count} steps")
        else:
            m.q_meas_last = q_meas.copy()
        # Plan selection: None means hold (abort a running plan); a new id starts when not executing.
        if plan is None:
            if m.mode == EXECUTING:
                m.plan = None
                return self._hold(m, HOLD, f"plan {m.plan_id} withdrawn: holding")
            return m
        plan_id = getattr(plan, "plan_id", None)
        if m.mode != EXECUTING:
            if plan_id not in (m.plan_id, m.done_plan_id, m.refused_plan_id):
                m = self._accept(m, t, q_meas, plan)
            if m.mode != EXECUTING:
                return m
        elif plan_id != m.plan_id:
            m.reason = f"plan {plan_id} waits: {m.plan_id} is executing"
        return self._track(m, t, q_meas)

    def _stop(self, m: ControllerMemory, x: np.ndarray, by: str) -> ControllerMemory:
        """The ``hold`` input: brake the command to rest, then keep it (see :meth:`step`)."""
        if m.mode in (IDLE, DONE):
            m.v_cmd = np.zeros(7)   # (at rest)
        if m.mode == STOPPED:
            self._brake(m)
            return m
        if x.shape == (14,) and np.isfinite(x[:7]).all():
            q_meas = x[:7]
            # The last command where the arm follows it (a step back to the measured position, which lags
            # the command by a period or two, would kick the arm backwards); the measured one otherwise.
            if not (m.initialized and np.max(np.abs(q_meas - m.q_cmd)) <= STOP_LATCH_TOLERANCE_RAD):
                m.q_cmd, m.v_cmd = q_meas.copy(), np.zeros(7)  # new arrays: the shell mirrors a new q_cmd
            m.initialized = True
        self._brake(m)
        log.warning("RcmController stopped by %s%s", by or "?",
                    f" during plan {m.plan_id}" if m.mode == EXECUTING else "")
        m.mode = STOPPED
        m.plan = None
        m.phase = ""
        m.reason = f"stopped by {by or '?'}"
        return m

    def _table(self, plan: Plan) -> PlanTable:
        """The plan's interpolation table (built on first use; a few recent plans are kept)."""
        table = self._tables.get(id(plan))
        if table is None or table.plan is not plan:
            if len(self._tables) >= 4:
                self._tables.clear()
            table = self._tables[id(plan)] = PlanTable(plan)
        return table

    def _track(self, m: ControllerMemory, t: float, q_meas: np.ndarray) -> ControllerMemory:
        c = self.config
        plan = m.plan
        tau = t - m.t_start
        table = self._table(plan)
        native = self._native
        if native is not None:
            code, q_new, v, seg, rcm_measured, rcm, track_m, track_rad, _ = native(
                table, tau, m.q_cmd, q_meas, self.kin._p_WR, c.kp_rotation, c.kp_position, c.max_rcm_error_m)
            if code != NEEDS_OSQP:
                self._record(m, plan, tau, rcm_measured, rcm, track_m, track_rad, table.phase[seg])
                if code == RCM_TOO_LARGE:
                    return self._rcm_fault(m)
                return self._advance(m, plan, tau, q_new, v, "solved")
        rcm_measured = self.kin.rcm_error(q_meas)
        q_ref, p_ref, R_ref, V_ff, phase = table.at(tau)
        R_WT, (px, py, pz), J_T, J_P, B, e_W, rcm, _, _ = self.kin.evaluate_raw(m.q_cmd)
        ex, ey, ez = p_ref[0] - px, p_ref[1] - py, p_ref[2] - pz
        rx, ry, rz = rotation_error_floats(R_WT, R_ref)
        self._record(m, plan, tau, rcm_measured, rcm, math.sqrt(ex * ex + ey * ey + ez * ez),
                     math.sqrt(rx * rx + ry * ry + rz * rz), phase)
        if rcm > c.max_rcm_error_m:
            return self._rcm_fault(m)
        kr, kp = c.kp_rotation, c.kp_position
        V = np.array((V_ff[0] + kr * rx, V_ff[1] + kr * ry, V_ff[2] + kr * rz,
                      V_ff[3] + kp * ex, V_ff[4] + kp * ey, V_ff[5] + kp * ez))
        v, status = self.qp.solve(J_T, V, J_P, B, e_W, m.q_cmd, q_nominal=q_ref)
        if v is None:
            m.solver = status
            return self._hold(m, FAULT, f"QP failed ({status}): holding")
        v = np.minimum(np.maximum(v, self._neg_v_max), self.v_max)   # never a jump beyond v_max * dt
        return self._advance(m, plan, tau, m.q_cmd + v * c.period_s, v, status)

    @staticmethod
    def _record(m: ControllerMemory, plan: Plan, tau: float, rcm_measured: float, rcm: float, track_m: float,
                track_rad: float, phase) -> None:
        m.rcm_error_measured_m = rcm_measured
        m.max_rcm_error_m = max(m.max_rcm_error_m, rcm_measured)
        m.rcm_error_m = rcm
        m.tracking_error_m = track_m
        m.tracking_error_rad = track_rad
        m.phase = str(phase)
        m.progress = float(min(1.0, tau / plan.duration_s)) if plan.duration_s > 0 else 1.0

    def _rcm_fault(self, m: ControllerMemory) -> ControllerMemory:
        limit = self.config.max_rcm_error_m
        return self._hold(m, FAULT, f"RCM error {m.rcm_error_m * 1e3:.2f} mm > {limit * 1e3:.2f} mm: holding")

    def _advance(self, m: ControllerMemory, plan: Plan, tau: float, q_new: np.ndarray, v: np.ndarray,
                 status: str) -> ControllerMemory:
        """The step's command (q_new = q_cmd + v dt, |v| <= v_max) and the plan's end."""
        c = self.config
        m.solver = status
        m.q_cmd = q_new
        m.v_cmd = v
        if tau >= plan.duration_s:
            settled = m.tracking_error_m <= c.done_tol_m and m.tracking_error_rad <= c.done_tol_rad
            if settled or tau >= plan.duration_s + c.settle_time_s:
                m.mode = DONE
                m.done_plan_id = plan.plan_id
                m.reason = "" if settled else (f"settle time over with tip error "
                                               f"{m.tracking_error_m * 1e3:.2f} mm")
        return m


class RcmController(LeafSystem):
    """Executes approved clip plans at 1 kHz: tip tracking through the trocar with the RCM QP.

    .. pydrake_system::

        name: RcmController
        input_ports:
        - panda.state_estimated
        - plan
        - hold
        - hold_by
        output_ports:
        - panda.position
        - status

    - ``panda.state_estimated``: (14,) measured [q; v] (rad, rad/s).
    - ``plan``: abstract; a :class:`lapclip.systems.types.Plan` approved by the operator gate, or None
      (hold; a running plan is aborted). A plan is executed once per plan_id, only when ``ok`` is True
      and its first sample matches the measured configuration.
    - ``hold``: abstract bool, the software STOP (systems/operator/stop_source.StopSource); obeyed before
      anything else: from the first period the command brakes to rest at the acceleration limits (brake.py;
      under 30 ms from 0.19 rad/s) and is held there while it is True (mode
      "stopped", reason "stopped by <by>"); a plan interrupted by it never resumes. Unconnected: False.
    - ``hold_by``: abstract str, who pressed STOP (read only while ``hold`` is True; unconnected: "").
    - ``panda.position``: (7,) commanded joint positions (rad), latched from the measured state at
      initialization, then ``q_cmd += v dt`` with |v| <= v_max.
    - ``status``: abstract :class:`lapclip.systems.types.ControllerStatus` (mode, phase, plan_id, progress,
      done, done_plan_id, holding, refused_plan_id, rcm_error_m (commanded), rcm_error_measured_m,
      max_rcm_error_m (measured, since the plan started), tracking_error_m, tracking_error_rad, solver,
      reason). A refused plan shows as ``plan_id`` = its id with ``holding`` True and the reason.

    State: two discrete groups, q_cmd and the rest of the memory (rcm/memory.MemoryCodec; ``memory(context)``
    decodes both); the 1 kHz update is a periodic discrete update, simultaneous with the plant's step (both
    read the state before it).

    On a QP failure, a stale or jumping measured state or an RCM error above the threshold it brakes the
    command to rest (brake.py, as for every hold) and reports why (mode "fault"); a new plan id is needed to
    move again.

    Args:
        plant: the controller's own finalized Panda + tool MultibodyPlant (not the simulation plant).
        p_WR: (3,) trocar point in W.
        config: ControllerConfig.
        limits: PandaLimits-like.
    """

    def __init__(self, plant, p_WR, config: ControllerConfig | None = None, limits=None):
        super().__init__()
        self.tracker = RcmTracker(plant, p_WR, config, limits)
        c = self.tracker.config
        self._state_port = self.DeclareVectorInputPort(name="panda.state_estimated", size=14)
        self._plan_port = self.DeclareAbstractInputPort(name="plan", model_value=AbstractValue.Make(None))
        self._hold_port = self.DeclareAbstractInputPort(name="hold", model_value=AbstractValue.Make(False))
        self._hold_by_port = self.DeclareAbstractInputPort(name="hold_by", model_value=AbstractValue.Make(""))
        # The memory is numeric discrete state (memory.MemoryCodec): the 1 kHz update is a discrete update,
        # simultaneous with the plant's step. q_cmd is a group of its own: panda.position (read by the station
        # every step) is a C++ state output port rather than a Python callback.
        self._codec = MemoryCodec()
        self._q_index = self.DeclareDiscreteState(7)
        self._mem_index = self.DeclareDiscreteState(self._codec.pack(ControllerMemory()))
        # The executing steps' fast path: one C++ call on the memory vector (NativeTrackStep.executor).
        self._fast = self.tracker._native
        if self._fast is not None:
            self._fast.use_memory_layout(memory.TRACKING_LAYOUT)
        self._executing, self._solved = self._codec.name(EXECUTING), self._codec.name("solved")
        self._fast_plans: dict[float, tuple] = {}
        self.DeclareStateOutputPort("panda.position", self._q_index)
        self.DeclareAbstractOutputPort(name="status", alloc=lambda: AbstractValue.Make(ControllerStatus()),
                                       calc=self._calc_status, prerequisites_of_calc={self.xd_ticket()})
        self.DeclareInitializationDiscreteUpdateEvent(self._initialize)
        self.DeclarePeriodicDiscreteUpdateEvent(period_sec=c.period_s, offset_sec=0.0, update=self._update)

    # ---- the memory in the context ----
    def memory(self, context) -> ControllerMemory:
        """The controller's memory in ``context`` (its own copy)."""
        return self._codec.unpack(context.get_discrete_state(self._q_index).value(),
                                  context.get_discrete_state(self._mem_index).value())

    def _write(self, m: ControllerMemory, discrete_state, q_changed: bool = True) -> None:
        discrete_state.get_mutable_vector(self._mem_index).set_value(self._codec.pack(m))
        if q_changed:
            discrete_state.get_mutable_vector(self._q_index).set_value(m.q_cmd)

    def _plan_value(self, context):
        return eval_or(self._plan_port, context, None)

    def _hold_value(self, context) -> tuple[bool, str]:
        if not eval_or(self._hold_port, context, False):  # unconnected (a controller alone): no STOP
            return False, ""
        by = self._hold_by_port.Eval(context) if self._hold_by_port.HasValue(context) else ""
        return True, str(by)

    def _initialize(self, context, discrete_state):
        m = self.memory(context)
        x = self._state_port.Eval(context)
        if np.all(np.isfinite(x)):
            m.q_cmd = np.array(x[:7], float)
            m.q_meas_last = m.q_cmd.copy()
            m.initialized = True
        self._write(m, discrete_state)

    def _fast_entry(self, handle: float):
        """(plan, its one-call step, its phases' handles, duration) of a plan handle (kept for a few plans)."""
        entry = self._fast_plans.get(handle)
        if entry is None:
            plan = self._codec.plan(handle)
            if plan is None:
                return None
            table = self.tracker._table(plan)
            phases = np.array([self._codec.name(str(p)) for p in table.phase], float)
            if len(self._fast_plans) >= 4:
                self._fast_plans.clear()
            entry = self._fast_plans[handle] = (plan, self._fast.executor(table), phases, float(plan.duration_s))
        return entry

    def _fast_step(self, t: float, x: np.ndarray, plan, q: np.ndarray, vec: np.ndarray, discrete_state) -> bool:
        """The executing step in one C++ call where nothing but tracking happens (the running plan on the
        input, STOP not pressed, before the plan's end, the measured state sound): the same numbers as
        RcmTracker.step (tests/test_rcm_native_step.py). False: the tracker takes the step."""
        if vec[memory.MODE] != self._executing:
            return False
        entry = self._fast_entry(float(vec[memory.PLAN]))
        if entry is None or entry[0] is not plan:
            return False
        _, execute, phases, duration = entry
        tau = t - vec[memory.T_START]
        if not tau < duration:
            return False
        c = self.tracker.config
        return execute(tau, duration, x, q, vec, discrete_state.get_mutable_vector(self._mem_index).get_mutable_value(),
                       discrete_state.get_mutable_vector(self._q_index).get_mutable_value(), phases, self._solved,
                       c.max_tracking_deviation_rad, float(c.stale_steps), self.tracker.kin._p_WR, c.kp_rotation,
                       c.kp_position, c.max_rcm_error_m) == 0

    def _update(self, context, discrete_state):
        q = context.get_discrete_state(self._q_index).value()
        vec = context.get_discrete_state(self._mem_index).value()
        x = self._state_port.Eval(context)
        plan = self._plan_value(context)
        hold, by = self._hold_value(context)
        if self._fast is not None and not hold and plan is not None and self._fast_step(
                context.get_time(), x, plan, q, vec, discrete_state):
            return
        m = self._codec.unpack(q, vec)
        q_before = m.q_cmd
        self.tracker.step(m, context.get_time(), x, plan, hold, by)
        # The tracker replaces q_cmd (never edits it in place).
        self._write(m, discrete_state, q_changed=m.q_cmd is not q_before)

    def _calc_status(self, context, output):
        output.set_value(self._codec.status(context.get_discrete_state(self._mem_index).value()))
