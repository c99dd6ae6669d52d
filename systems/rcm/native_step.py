"""The RCM controller's tracking step in C++ (systems/native/tracker_kernels.cpp), where the kernels are built.

:class:`NativeTrackStep` holds the kernel's constants (the joint chain read from the controller's plant as
rcm/fastkin.py reads it, the tool's frames, the QP's limits and weights, all fixed at construction like
the tracker's RcmQp) and one native copy of each plan's interpolation table. One call is what
RcmTracker._track computes in Python with Drake's kinematics and OSQP; the QP is solved exactly by an
active set and the Python path with OSQP takes over for a step where that does not settle
(tests/test_rcm_native_step.py compares the two paths).
"""

from __future__ import annotations

import logging

import numpy as np

from lapclip.systems.rcm.fastkin import BatchKinematics
from lapclip.systems.rcm.plan_table import PlanTable

log = logging.getLogger(__name__)

STEPPED, RCM_TOO_LARGE, NEEDS_OSQP = 0, 1, 2


class NativeTrackStep:
    """The C++ tracking step of one RcmTracker.

    Args:
        module: the native kernels' module (lapclip.systems.native.kernels()).
        plant: the controller's finalized Panda + tool plant.
        kin: the tracker's RcmKinematics (tool frames S and T).
        qp: the tracker's RcmQp (limits, weights, period).
    """

    def __init__(self, module, plant, kin, qp):
        chain = BatchKinematics(plant, kin.p_WR)
        self._module = module
        self.core = module.TrackerCore(
            chain._A, chain.X_LS, kin.R_ST, kin.p_ST, qp.q_min, qp.q_max, qp.v_max, qp.Q, qp.dt, qp.eps, qp.w_c,
            qp.k_c, qp.k_rcm)
        self._tables: dict[int, tuple] = {}

    @classmethod
    def make(cls, plant, kin, qp):
        """The step, or None where the kernels are not built (or turned off) or the plant is not a 7-joint
        chain the kernel can read (the Python path runs then)."""
        from lapclip.systems.native import kernels

        module = kernels()
        if module is None or not hasattr(module, "TrackerCore"):
            return None
        try:
            return cls(module, plant, kin, qp)
        except ValueError as e:
            log.info("the controller's native step is unused: %s", e)
            return None

    def table(self, table: PlanTable):
        """The native copy of a plan table (made on first use; a few recent ones are kept)."""
        entry = self._tables.get(id(table))
        if entry is None or entry[0] is not table:
            if len(self._tables) >= 4:
                self._tables.clear()
            K = table.K
            w = np.asarray(table.w, float).reshape(K - 1, 3)
            V = np.asarray(table.V_ff, float).reshape(K - 1, 6)
            native = self._module.TrackerTable(np.asarray(table.t, float), table.q, np.asarray(table.p, float),
                                               table.R, w, V)
            entry = self._tables[id(table)] = (table, native)
        return entry[1]

    def __call__(self, table: PlanTable, tau: float, q_cmd, q_meas, p_WR, kp_rotation: float, kp_position: float,
                 max_rcm_error_m: float):
        """(code, q_new (7,), v (7,), segment, rcm_measured_m, rcm_m, tracking_m, tracking_rad, qp_iterations);
        code STEPPED, RCM_TOO_LARGE (nothing stepped) or NEEDS_OSQP (nothing stepped)."""
        return self.core.track(self.table(table), tau, q_cmd, q_meas, p_WR, kp_rotation, kp_position,
                               max_rcm_error_m)

    def use_memory_layout(self, offsets) -> None:
        """Where :meth:`execute` finds and writes the controller's memory fields (memory.TRACKING_LAYOUT)."""
        self.core.set_memory_layout(np.asarray(offsets, np.int64))

    def executor(self, table: PlanTable):
        """The bound one-call step of a plan table: ``f(tau, duration, x, q_cmd, mem, mem_out, q_out,
        phase_handles, solved_handle, max_dev, stale_steps, p_WR, kp_rotation, kp_position, max_rcm_error_m)``
        -> 0 (stepped: mem_out and q_out written) or 1 (nothing written: take the Python step). The executing
        controller's whole step on its memory vector (RcmController's fast path; tracker_kernels.cpp
        ``execute``)."""
        import functools

        return functools.partial(self.core.execute, self.table(table))
