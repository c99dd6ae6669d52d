"""RCM-constrained differential IK as a small QP in joint velocities, solved with the osqp package.

Frames (rcm-math.md): W world, S a frame on the shaft (S_z along the shaft), T the tool tip, C the
trocar point (fixed in W), P the point on the shaft closest to C.

The QP (variables v, the 7 joint velocities, rad/s) for one control period dt:

    min  1/2 |J_T v - V_des|^2_Q + 1/2 eps |v|^2 + 1/2 w_c |v - k_c (q_nom - q)|^2
    s.t. B J_P v = k_rcm B e / dt                       (RCM, 2 rows)
         max(v_min, (q_min - q)/dt) <= v <= min(v_max, (q_max - q)/dt)

It is set up once (fixed CSC sparsity: P dense upper triangle, A = [B J_P (dense 2x7); I_7]) and then
updated in place and warm-started every call.
"""

from __future__ import annotations

import numpy as np
import osqp
import scipy.sparse as sp

from lapclip.systems.rcm.ptsd import skew


def rcm_point_error(p_WS: np.ndarray, n_W: np.ndarray, p_WC: np.ndarray):
    """Closest shaft point to the trocar point.

    Args:
        p_WS: (3,) origin of the shaft frame S in W (m).
        n_W: (3,) unit shaft axis (S_z) in W.
        p_WC: (3,) trocar point in W (m).

    Returns:
        (lam, p_WP, e_W): signed distance along the shaft from S to P (m), P (3,), and the lateral error
        e = p_C - p_P (3,), perpendicular to n (its norm is the RCM error, m).
    """
    lam = float((p_WC - p_WS) @ n_W)
    p_WP = p_WS + lam * n_W
    return lam, p_WP, p_WC - p_WP


def lateral_basis(n_W: np.ndarray) -> np.ndarray:
    """(2, 3) orthonormal rows perpendicular to the unit vector n (3,)."""
    x, y, z = float(n_W[0]), float(n_W[1]), float(n_W[2])
    if abs(x) < 0.9:        # b1 = n x e_x
        b1 = (0.0, z, -y)
    else:                   # b1 = n x e_y
        b1 = (-z, 0.0, x)
    s = 1.0 / (b1[0] ** 2 + b1[1] ** 2 + b1[2] ** 2) ** 0.5
    b1 = (b1[0] * s, b1[1] * s, b1[2] * s)
    b2 = (y * b1[2] - z * b1[1], z * b1[0] - x * b1[2], x * b1[1] - y * b1[0])   # n x b1
    return np.array((b1, b2))


def shaft_point_jacobian(J_S: np.ndarray, lam: float, n_W: np.ndarray) -> np.ndarray:
    """(3, nv) translational Jacobian of the shaft point at S + lam n (lam held), from J_S (6, nv) rows
    [w; v] of frame S's origin in W: J_P = J_v,S - [lam n]x J_w,S."""
    return J_S[3:] - skew(lam * n_W) @ J_S[:3]


def shift_jacobian(J_S: np.ndarray, p_SoTo_W: np.ndarray) -> np.ndarray:
    """(6, nv) spatial Jacobian of a point T rigidly attached to S, from J_S (6, nv) and p_SoTo_W (3,)."""
    J = J_S.copy()
    J[3:] -= skew(p_SoTo_W) @ J_S[:3]
    return J


class RcmQp:
    """The RCM diff-IK QP for an n-joint arm (n = 7 for the Panda), built once, updated per solve.

    Args:
        q_min, q_max: (n,) joint position limits (rad).
        v_max: (n,) joint speed limits (rad/s), symmetric.
        dt: control period (s) used for the position limits over the step and the RCM correction.
        task_weight: (6,) diagonal of Q for the twist rows [w; v] (units: w rows weight rad/s, v rows m/s).
        eps: damping on |v|^2.
        centring_weight: w_c, weight of the joint-centring term (null-space use of the redundancy).
        centring_gain: k_c (1/s): centring velocity k_c (q_nom - q).
        rcm_gain: k_rcm in (0, 1]: fraction of the lateral RCM error removed per step.
        eps_abs, eps_rel, max_iter: OSQP settings.
    """

    def __init__(self, q_min, q_max, v_max, dt: float = 1e-3, task_weight=None, eps: float = 1e-6,
                 centring_weight: float = 1e-3, centring_gain: float = 1.0, rcm_gain: float = 0.2,
                 eps_abs: float = 1e-6, eps_rel: float = 1e-6, max_iter: int = 1000):
        self.q_min = np.asarray(q_min, float)
        self.q_max = np.asarray(q_max, float)
        self.v_max = np.asarray(v_max, float)
        self.n = n = len(self.q_min)
        self.dt = float(dt)
        self.Q = np.ones(6) if task_weight is None else np.asarray(task_weight, float)
        self.eps = float(eps)
        self.w_c = float(centring_weight)
        self.k_c = float(centring_gain)
        self.k_rcm = float(rcm_gain)
        # Fixed sparsity: P dense upper triangle (column-major order of scipy's CSC).
        self._triu = np.triu_indices(n)
        P0 = sp.csc_matrix(np.triu(np.ones((n, n))))
        self._P_order = self._csc_order(P0, n)
        A0 = sp.csc_matrix(np.vstack((np.ones((2, n)), np.eye(n))))
        self._A_rows = A0.indices.copy()
        self._n_con = 2 + n
        self._solver = osqp.OSQP()
        self._solver.setup(P0, np.zeros(n), A0, -np.ones(self._n_con), np.ones(self._n_con),
                           verbose=False, warm_starting=True, polishing=False, eps_abs=eps_abs,
                           eps_rel=eps_rel, max_iter=max_iter, check_termination=5,
                           adaptive_rho=True, scaling=10)
        self._Ax = np.ones(A0.nnz)
        self._P_flat = self._P_order[0] * n + self._P_order[1]
        self._P_diag = np.flatnonzero(self._P_order[0] == self._P_order[1])
        self._sqrtQ = np.sqrt(self.Q)[:, None]
        self._q_mid = 0.5 * (self.q_min + self.q_max)
        self._neg_v_max = -self.v_max
        self._l = np.zeros(self._n_con)
        self._u = np.zeros(self._n_con)
        self.last_status = "not solved"
        self.last_iter = 0

    @staticmethod
    def _csc_order(P0, n):
        """(rows, cols) of the upper-triangle entries in the CSC data order."""
        rows, cols = [], []
        for j in range(n):
            for k in range(P0.indptr[j], P0.indptr[j + 1]):
                rows.append(P0.indices[k])
                cols.append(j)
        return np.array(rows), np.array(cols)

    def _bounds_into(self, q, lo, hi):
        np.subtract(self.q_min, q, out=lo)
        lo *= 1.0 / self.dt
        np.maximum(lo, self._neg_v_max, out=lo)
        np.minimum(lo, self.v_max, out=lo)
        np.subtract(self.q_max, q, out=hi)
        hi *= 1.0 / self.dt
        np.minimum(hi, self.v_max, out=hi)
        np.maximum(hi, self._neg_v_max, out=hi)

    def bounds(self, q: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Joint-velocity bounds (n,), (n,) combining speed limits and position limits over one step.

        The position terms are clipped into the speed range first, so a q outside its limits gives the
        fastest velocity back towards the range instead of an infeasible problem.
        """
        lo, hi = np.empty(self.n), np.empty(self.n)
        self._bounds_into(np.asarray(q, float), lo, hi)
        return lo, hi

    def solve(self, J_T: np.ndarray, V_des: np.ndarray, J_P: np.ndarray, B: np.ndarray,
              e: np.ndarray, q: np.ndarray, q_nominal: np.ndarray | None = None,
              centring_weight: float | None = None):
        """Solve for joint velocities.

        Args:
            J_T: (6, n) tip spatial Jacobian in W, rows [w; v].
            V_des: (6,) desired tip twist in W [w; v] (rad/s, m/s).
            J_P: (3, n) translational Jacobian of the shaft point closest to the trocar (lambda held).
            B: (2, 3) lateral basis perpendicular to the shaft.
            e: (3,) lateral RCM error p_C - p_P (m).
            q: (n,) current joint positions (rad).
            q_nominal: (n,) centring target (rad); defaults to the middle of the joint range.
            centring_weight: overrides the constructor's w_c for this call (e.g. 0 to polish).

        Returns:
            (v, status): v (n,) rad/s (None when the solver failed), status the OSQP status string.
        """
        w_c = self.w_c if centring_weight is None else float(centring_weight)
        Js = J_T * self._sqrtQ                          # (6, n), rows scaled by sqrt(Q)
        Px = np.take(Js.T @ Js, self._P_flat)           # upper triangle in CSC order
        Px[self._P_diag] += self.eps + w_c
        if q_nominal is None:
            q_nominal = self._q_mid
        g = (J_T.T @ (self.Q * V_des)) + (w_c * self.k_c) * (q_nominal - q)
        np.negative(g, out=g)
        BJ = B @ J_P                                    # (2, n)
        Ax = self._Ax                                   # CSC column j: [BJ[0, j], BJ[1, j], 1]
        Ax[0::3] = BJ[0]
        Ax[1::3] = BJ[1]
        l, u = self._l, self._u
        np.dot(B, e, out=l[:2])
        l[:2] *= self.k_rcm / self.dt
        u[:2] = l[:2]
        self._bounds_into(q, l[2:], u[2:])
        self._solver.update(Px=Px, Ax=Ax, q=g, l=l, u=u)
        res = self._solver.solve(raise_error=False)
        status = res.info.status
        self.last_status = status
        self.last_iter = res.info.iter
        if status not in ("solved", "solved inaccurate") or not np.all(np.isfinite(res.x)):
            return None, status
        return np.array(res.x), status
