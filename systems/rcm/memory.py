"""The RcmController's memory: :class:`ControllerMemory` and its numeric form in the controller's context.

The tracker (controller.RcmTracker) works on a ControllerMemory object. The LeafSystem keeps it as a discrete
state vector (:class:`MemoryCodec`): a 1 kHz discrete update copies a few dozen numbers, where an abstract
Python value was cloned twice per step (into the update's scratch state and back) and made Drake redo its
witness functions after every step. Strings and plans travel as handles into the codec's own tables; both
tables only ever add entries (the plans table keeps the most recent ``max_plans``), so a handle in any
context, cloned or not, names the same immutable value for as long as it is held.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from lapclip.systems.types import ControllerStatus, Plan

IDLE, EXECUTING, DONE, HOLD, FAULT, STOPPED = "idle", "executing", "done", "hold", "fault", "stopped"


@dataclass
class ControllerMemory:
    """The controller's state (RcmController keeps it in its context as a MemoryCodec vector).

    Attributes:
        initialized: q_cmd has been latched from the measured state.
        q_cmd: (7,) commanded joint positions (rad); v_cmd: (7,) its velocity (rad/s; STOP brakes it).
        mode: idle | executing | done | hold | fault | stopped (the ``hold`` input: STOP pressed).
        plan: the plan being (or last) executed; shared, never modified (plans are immutable).
        plan_id: its id ("" when none).
        t_start: simulation time at which it started (s).
        done_plan_id: id of the last plan that finished.
        refused_plan_id: id of the last plan refused (not ok, wrong start, ...), so it is reported once.
        reason: why the controller holds or refused (empty when all is well).
        phase: current plan phase ("" when none).
        progress: fraction of the plan's duration elapsed (0..1).
        rcm_error_m, tracking_error_m, tracking_error_rad: at the last step (commanded configuration).
        rcm_error_measured_m: RCM error of the measured configuration at the last step (m).
        max_rcm_error_m: largest measured RCM error since the current plan started (m).
        solver: last QP status.
        q_meas_last: (7,) last measured q (stale detection); stale_count: unchanged steps.
    """

    initialized: bool = False
    q_cmd: np.ndarray = field(default_factory=lambda: np.zeros(7))
    v_cmd: np.ndarray = field(default_factory=lambda: np.zeros(7))
    mode: str = IDLE
    plan: Plan | None = None
    plan_id: str = ""
    t_start: float = 0.0
    done_plan_id: str = ""
    refused_plan_id: str = ""
    reason: str = ""
    phase: str = ""
    progress: float = 0.0
    rcm_error_m: float = float("nan")
    tracking_error_m: float = float("nan")
    tracking_error_rad: float = float("nan")
    solver: str = "not run"
    q_meas_last: np.ndarray = field(default_factory=lambda: np.full(7, np.nan))
    stale_count: int = 0
    rcm_error_measured_m: float = float("nan")
    max_rcm_error_m: float = float("nan")

    def __deepcopy__(self, memo):
        # Shares the (immutable) plan and the str/float fields, copies the three arrays.
        new = object.__new__(type(self))
        d = new.__dict__
        d.update(self.__dict__)
        d["q_cmd"] = self.q_cmd.copy()
        d["q_meas_last"] = self.q_meas_last.copy()
        d["v_cmd"] = self.v_cmd.copy()
        return new

    def status(self) -> ControllerStatus:
        """The value published on the ``status`` port."""
        return ControllerStatus(
            mode=self.mode, phase=self.phase or self.mode, plan_id=self.plan_id, progress=self.progress,
            done=self.mode == DONE, done_plan_id=self.done_plan_id, holding=self.mode in (HOLD, FAULT, STOPPED),
            refused_plan_id=self.refused_plan_id, rcm_error_m=self.rcm_error_m,
            rcm_error_measured_m=self.rcm_error_measured_m, max_rcm_error_m=self.max_rcm_error_m,
            tracking_error_m=self.tracking_error_m, tracking_error_rad=self.tracking_error_rad,
            solver=self.solver, reason=self.reason)


# The vector's layout (q_cmd is the controller's other discrete state, its panda.position output).
_STR_FIELDS = ("mode", "plan_id", "done_plan_id", "refused_plan_id", "reason", "phase", "solver")
_FLOAT_FIELDS = ("t_start", "progress", "rcm_error_m", "tracking_error_m", "tracking_error_rad",
                 "rcm_error_measured_m", "max_rcm_error_m")
_HEAD = 3 + len(_STR_FIELDS) + len(_FLOAT_FIELDS)      # initialized, stale_count, plan handle, strings, floats
_V = slice(_HEAD, _HEAD + 7)
_Q_LAST = slice(_HEAD + 7, _HEAD + 14)
_NO_Q = np.zeros(7)     # (status does not read q_cmd)
# Offsets of single fields in the vector.
STALE, PLAN = 1, 2
MODE, PLAN_ID, DONE_PLAN_ID, REFUSED_PLAN_ID, REASON, PHASE, SOLVER = range(3, 3 + len(_STR_FIELDS))
(T_START, PROGRESS, RCM_ERROR, TRACKING_M, TRACKING_RAD, RCM_MEASURED,
 MAX_RCM) = range(3 + len(_STR_FIELDS), _HEAD)
# What a tracking step changes, in the order of the native step's layout (native/tracker_kernels.cpp).
TRACKING_LAYOUT = (STALE, _Q_LAST.start, _V.start, RCM_MEASURED, MAX_RCM, RCM_ERROR, TRACKING_M, TRACKING_RAD,
                   PHASE, PROGRESS, SOLVER)


class MemoryCodec:
    """ControllerMemory <-> a vector of :attr:`size` floats (plus q_cmd, kept apart).

    Round trip: ``unpack(m.q_cmd, pack(m))`` equals ``m`` field by field (the plan: the same object).

    Args:
        max_plans: plans held for their handles (the newest; a context whose plan has been let go
            cannot be unpacked: a clear error).
    """

    size = _HEAD + 14

    def __init__(self, max_plans: int = 64):
        self._names: list[str] = [""]
        self._name_ids: dict[str, int] = {"": 0}
        self._plans: dict[int, Plan] = {}
        self._plan_handles: dict[int, int] = {}     # id(plan) -> handle (the plan is held: ids stay unique)
        self._next_plan = 1
        self._max_plans = int(max_plans)

    def name(self, s) -> float:
        """The handle of the string ``s`` (added on first use)."""
        return self._name(s)

    def plan(self, handle: float):
        """The plan of a handle (None for 0 or one no longer held)."""
        return self._plans.get(int(handle)) if handle else None

    def _name(self, s) -> float:
        s = str(s)
        i = self._name_ids.get(s)
        if i is None:
            i = self._name_ids[s] = len(self._names)
            self._names.append(s)
        return float(i)

    def _plan_handle(self, plan) -> float:
        if plan is None:
            return 0.0
        h = self._plan_handles.get(id(plan))
        if h is None or self._plans.get(h) is not plan:
            h = self._next_plan
            self._next_plan += 1
            self._plans[h] = plan
            self._plan_handles[id(plan)] = h
            while len(self._plans) > self._max_plans:
                old = next(iter(self._plans))
                self._plan_handles.pop(id(self._plans.pop(old)), None)
        return float(h)

    def pack(self, m: ControllerMemory) -> np.ndarray:
        """The vector of ``m`` (all but q_cmd)."""
        name = self._name
        out = np.empty(self.size)
        out[:_HEAD] = (1.0 if m.initialized else 0.0, float(m.stale_count), self._plan_handle(m.plan),
                       name(m.mode), name(m.plan_id), name(m.done_plan_id), name(m.refused_plan_id),
                       name(m.reason), name(m.phase), name(m.solver),
                       m.t_start, m.progress, m.rcm_error_m, m.tracking_error_m, m.tracking_error_rad,
                       m.rcm_error_measured_m, m.max_rcm_error_m)
        out[_V] = m.v_cmd
        out[_Q_LAST] = m.q_meas_last
        return out

    def status(self, vec: np.ndarray) -> ControllerStatus:
        """The ``status`` of the memory a vector holds (ControllerMemory.status of its unpacked memory)."""
        return self.unpack(_NO_Q, vec).status()

    def unpack(self, q_cmd: np.ndarray, vec: np.ndarray) -> ControllerMemory:
        """A new ControllerMemory from q_cmd (7,) and a vector made by :meth:`pack` (its own arrays)."""
        vec = np.asarray(vec, float)
        if vec.shape != (self.size,):
            raise ValueError(f"controller memory vector has shape {vec.shape}, expected ({self.size},)")
        head = vec[:_HEAD].tolist()
        h = int(head[2])
        if h and h not in self._plans:
            raise ValueError(f"controller memory names plan handle {h}, no longer held (the newest "
                             f"{self._max_plans} are)")
        names = self._names
        m = ControllerMemory(initialized=head[0] != 0.0, stale_count=int(head[1]), plan=self._plans[h] if h else None,
                             q_cmd=np.array(q_cmd, float), v_cmd=vec[_V].copy(), q_meas_last=vec[_Q_LAST].copy())
        d = m.__dict__
        for k, name in enumerate(_STR_FIELDS):
            d[name] = names[int(head[3 + k])]
        for k, name in enumerate(_FLOAT_FIELDS):
            d[name] = head[3 + len(_STR_FIELDS) + k]
        return m


__all__ = ["ControllerMemory", "MemoryCodec", "IDLE", "EXECUTING", "DONE", "HOLD", "FAULT", "STOPPED"]
