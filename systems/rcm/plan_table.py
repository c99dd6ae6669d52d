"""A plan's reference in time: joint and tip positions, orientation and the feed-forward twist.

:func:`plan_reference` is the plain definition; :class:`PlanTable` gives the same at the controller's 1 kHz
without the per-call search, rotation log and most allocations (tests/test_rcm_controller.py compares them).
"""

from __future__ import annotations

import math
from bisect import bisect_right

import numpy as np

from lapclip.systems.rcm.kinematics import rotation_error
from lapclip.systems.types import Plan


def plan_reference(plan: Plan, tau: float):
    """Reference at plan time tau (s): (q_ref (7,), p_ref (3,), R_ref (3, 3), V_ff (6,) [w; v] in W,
    phase). Linear interpolation between samples; the feed-forward twist is the sample-to-sample
    twist; beyond the end the last sample with zero twist."""
    t_s = plan.t_s
    K = len(t_s)
    if tau >= t_s[-1]:
        return plan.q[-1], plan.p_WT[-1], plan.R_WT[-1], np.zeros(6), plan.phase[-1]
    k = max(0, min(int(np.searchsorted(t_s, tau, side="right")) - 1, K - 2))
    h = t_s[k + 1] - t_s[k]
    a = (tau - t_s[k]) / h if h > 0 else 0.0
    w = rotation_error(plan.R_WT[k], plan.R_WT[k + 1])
    q_ref = plan.q[k] + a * (plan.q[k + 1] - plan.q[k])
    p_ref = plan.p_WT[k] + a * (plan.p_WT[k + 1] - plan.p_WT[k])
    R_ref = _exp_so3(a * w) @ plan.R_WT[k]
    V_ff = np.concatenate((w / h, (plan.p_WT[k + 1] - plan.p_WT[k]) / h)) if h > 0 else np.zeros(6)
    return q_ref, p_ref, R_ref, V_ff, plan.phase[k]


class PlanTable:
    """Interpolation data of one (immutable) plan, computed once: per segment k the joint and tip
    increments, the rotation vector w_k taking R_WT[k] to R_WT[k + 1] and the feed-forward twist
    [w_k; dp_k] / h_k. :meth:`at` gives what :func:`plan_reference` gives (the controller's 1 kHz
    path; tests/test_rcm_controller.py compares the two) without the per-call searchsorted, rotation
    log and most array allocations."""

    __slots__ = ("plan", "t", "K", "q", "dq", "p", "dp", "R", "w", "V_ff", "phase", "end")

    def __init__(self, plan: Plan):
        self.plan = plan
        t_s = np.asarray(plan.t_s, float)
        self.t = t_s.tolist()
        self.K = K = len(self.t)
        self.q = np.asarray(plan.q, float)
        self.dq = self.q[1:] - self.q[:-1]
        p = np.asarray(plan.p_WT, float)
        self.p = p.tolist()
        self.dp = (p[1:] - p[:-1]).tolist()
        self.R = np.asarray(plan.R_WT, float)
        self.w = [rotation_error(self.R[k], self.R[k + 1]).tolist() for k in range(K - 1)]
        self.V_ff = []
        for k in range(K - 1):
            h = self.t[k + 1] - self.t[k]
            if h > 0:
                w, dp = self.w[k], self.dp[k]
                self.V_ff.append([w[0] / h, w[1] / h, w[2] / h, dp[0] / h, dp[1] / h, dp[2] / h])
            else:
                self.V_ff.append([0.0] * 6)
        self.phase = list(plan.phase)
        self.end = (plan.q[-1], self.p[-1], plan.R_WT[-1], [0.0] * 6, plan.phase[-1])

    def at(self, tau: float):
        """(q_ref (7,) array, p_ref [3 floats], R_ref (3, 3), V_ff [6 floats] [w; v] in W, phase) at
        plan time tau (s); do not modify the returned lists."""
        t = self.t
        if tau >= t[-1]:
            return self.end
        k = bisect_right(t, tau) - 1
        if k < 0:
            k = 0
        elif k > self.K - 2:
            k = self.K - 2
        h = t[k + 1] - t[k]
        a = (tau - t[k]) / h if h > 0 else 0.0
        q_ref = self.q[k] + a * self.dq[k]
        pk, dpk = self.p[k], self.dp[k]
        p_ref = [pk[0] + a * dpk[0], pk[1] + a * dpk[1], pk[2] + a * dpk[2]]
        w = self.w[k]
        E = _exp_so3_of(a * w[0], a * w[1], a * w[2])
        R_ref = self.R[k].copy() if E is None else E @ self.R[k]
        return q_ref, p_ref, R_ref, self.V_ff[k], self.phase[k]


def _exp_so3(w: np.ndarray) -> np.ndarray:
    E = _exp_so3_of(float(w[0]), float(w[1]), float(w[2]))
    return np.eye(3) if E is None else E


def _exp_so3_of(wx: float, wy: float, wz: float):
    """Rodrigues' formula exp(skew(w)) (3, 3) on floats; None for |w| < 1e-12 (the identity)."""
    th = math.sqrt(wx * wx + wy * wy + wz * wz)
    if th < 1e-12:
        return None
    x, y, z = wx / th, wy / th, wz / th
    s = math.sin(th)
    c1 = 1.0 - math.cos(th)
    xy, xz, yz = c1 * (x * y), c1 * (x * z), c1 * (y * z)
    return np.array(((1.0 - c1 * (y * y + z * z), xy - s * z, xz + s * y),
                     (xy + s * z, 1.0 - c1 * (x * x + z * z), yz - s * x),
                     (xz - s * y, yz + s * x, 1.0 - c1 * (x * x + y * y))))
