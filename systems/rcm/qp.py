"""RCM-constrained differential IK as a small QP in joint velocities, solved with the osqp package.

Frames (docs/reference/rcm-math.md): W world, S a frame on the shaft (S_z along the shaft), T the tool tip, C the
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


def rcm_point_error(p_WS: np.ndarray, n_W: np.ndarray, p_WR: np.ndarray):
    """Closest shaft point to the trocar point.

    Args:
        p_WS: (3,) origin of the shaft frame S in W (m).
        n_W: (3,) unit shaft axis (S_z) in W.
        p_WR: (3,) trocar point in W (m).

    Returns:
        (lam, p_WP, e_W): signed distance along the shaft from S to P (m), P (3,), and the lateral error
        e = p_C - p_P (3,), perpendicular to n (its norm is the RCM error, m).
    """
    lam = float((p_WR - p_WS) @ n_W)
    p_WP = p_WS + lam * n_W
    return lam, p_WP, p_WR - p_WP


def lateral_basis(n_W: np.ndarray) -> np.ndarray:
    """(2, 3) orthonormal rows perpendicular to the unit vector n (3,)."""
    return lateral_basis_of(float(n_W[0]), float(n_W[1]), float(n_W[2]))


def lateral_basis_of(x: float, y: float, z: float) -> np.ndarray:
    """:func:`lateral_basis` of the unit vector (x, y, z) given as floats."""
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


def _frozen(value) -> np.ndarray:
    a = np.array(value, float)
    a.flags.writeable = False
    return a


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
        self._lim = np.zeros((2, len(q_min)))        # rows q_min, q_max (the bounds are one (2, n) op)
        self.q_min = q_min
        self.q_max = q_max
        self.v_max = v_max
        self.n = n = len(self.q_min)
        self.dt = dt
        self.Q = np.ones(6) if task_weight is None else task_weight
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
        self._Ax_BJ = self._Ax.reshape(n, 3)[:, :2]     # CSC column j: [BJ[0, j], BJ[1, j], 1]
        self._P_flat = self._P_order[0] * n + self._P_order[1]
        self._P_diag = np.flatnonzero(self._P_order[0] == self._P_order[1])
        self._P_diag_add = {}                            # eps + w_c on the diagonal, per (eps, w_c)
        self._q_mid = 0.5 * (self.q_min + self.q_max)
        self._lu = np.zeros((2, self._n_con))            # rows l, u (contiguous, as OSQP takes them)
        self._l = self._lu[0]
        self._u = self._lu[1]
        self._lu_rcm = self._lu[:, :2]
        self._lu_box = self._lu[:, 2:]
        # The extension's solver object: update/solve without the Python wrapper's per-call overhead
        # (its update clamps l, u at +-OSQP_INFTY, a no-op for the bounds here, finite when v_max is,
        # and caches data for derivatives, which are not used). Falls back to the public API if the
        # extension object is missing or v_max has infinite entries.
        ext = getattr(self._solver, "_solver", None)
        self._ext = ext if all(hasattr(ext, a) for a in ("update_data_vec", "update_data_mat", "solve",
                                                           "info", "solution")) else None
        self.last_status = "not solved"
        self.last_iter = 0

    # Limits and weights are attributes (the planner swaps the limits of its IK QP); the arrays derived
    # from them are refreshed on assignment. The stored arrays are read-only copies, so an in-place
    # edit (which would bypass the refresh) fails instead of being silently ignored.
    @property
    def q_min(self) -> np.ndarray:
        return self._q_min

    @q_min.setter
    def q_min(self, value):
        self._q_min = _frozen(value)
        self._lim[0] = self._q_min

    @property
    def q_max(self) -> np.ndarray:
        return self._q_max

    @q_max.setter
    def q_max(self, value):
        self._q_max = _frozen(value)
        self._lim[1] = self._q_max

    @property
    def v_max(self) -> np.ndarray:
        return self._v_max

    @v_max.setter
    def v_max(self, value):
        self._v_max = _frozen(value)
        self._neg_v_max = -self._v_max
        self._v_finite = bool(np.all(np.isfinite(self._v_max)))   # else the bounds need OSQP_INFTY

    @property
    def dt(self) -> float:
        return self._dt

    @dt.setter
    def dt(self, value):
        self._dt = float(value)
        self._inv_dt = 1.0 / self._dt

    @property
    def Q(self) -> np.ndarray:
        return self._Q

    @Q.setter
    def Q(self, value):
        self._Q = _frozen(value)
        self._negQ = -self._Q
        self._sqrtQ = np.sqrt(self._Q)[:, None]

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
        lo *= self._inv_dt
        np.maximum(lo, self._neg_v_max, out=lo)
        np.minimum(lo, self.v_max, out=lo)
        np.subtract(self.q_max, q, out=hi)
        hi *= self._inv_dt
        np.minimum(hi, self.v_max, out=hi)
        np.maximum(hi, self._neg_v_max, out=hi)

    def _box_into(self, q, box):
        """Both bound rows at once into box (2, n): clip((q_lim - q) / dt, -v_max, v_max), the same
        numbers as :meth:`_bounds_into` (clipping to [-v, v] in either order gives the same value)."""
        np.subtract(self._lim, q, out=box)
        box *= self._inv_dt
        np.maximum(box, self._neg_v_max, out=box)
        np.minimum(box, self._v_max, out=box)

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
        Raises:
            KeyboardInterrupt: a Ctrl-C arrived during the solve (OSQP's "interrupted").
        """
        w_c = self.w_c if centring_weight is None else float(centring_weight)
        Js = J_T * self._sqrtQ                          # (6, n), rows scaled by sqrt(Q)
        Px = (Js.T @ Js).take(self._P_flat)             # upper triangle in CSC order
        key = (self.eps, w_c)
        add = self._P_diag_add.get(key)
        if add is None:
            add = np.zeros(len(self._P_flat))
            add[self._P_diag] = self.eps + w_c
            if len(self._P_diag_add) > 8:
                self._P_diag_add.clear()
            self._P_diag_add[key] = add
        Px += add                                       # (+0.0 off the diagonal)
        if q_nominal is None:
            q_nominal = self._q_mid
        # g = -(J_T' Q V + w_c k_c (q_nom - q)), written with the signs folded in (same numbers).
        g = J_T.T @ (self._negQ * V_des)
        g += (w_c * self.k_c) * (q - q_nominal)
        self._Ax_BJ[...] = (B @ J_P).T                  # CSC column j: [BJ[0, j], BJ[1, j], 1]
        Ax = self._Ax
        be = B @ e
        be *= self.k_rcm / self._dt
        self._lu_rcm[...] = be                          # RCM rows: l = u = k_rcm B e / dt
        self._box_into(q, self._lu_box)
        l, u = self._l, self._u
        ext = self._ext
        if ext is not None and self._v_finite:
            ext.update_data_vec(q=g, l=l, u=u)
            ext.update_data_mat(P_x=Px, P_i=None, A_x=Ax, A_i=None)
            ext.solve()
            info = ext.info
            status = info.status
            self.last_status = status
            self.last_iter = info.iter
            x = ext.solution.x
        else:
            self._solver.update(Px=Px, Ax=Ax, q=g, l=l, u=u)
            res = self._solver.solve(raise_error=False)
            status = res.info.status
            self.last_status = status
            self.last_iter = res.info.iter
            x = np.array(res.x)
        if status == "interrupted":
            # OSQP catches a Ctrl-C (SIGINT) that lands inside its solve and returns this status instead of
            # letting Python see the signal: the user's interrupt, not a failure of the QP.
            raise KeyboardInterrupt("the QP solve was interrupted (Ctrl-C)")
        if (status != "solved" and status != "solved inaccurate") or not np.isfinite(x).all():
            return None, status
        return x, status
