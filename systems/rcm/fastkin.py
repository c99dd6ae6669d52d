"""Batched arm kinematics in numpy: many configurations per call (the planner's search and verification).

:class:`BatchKinematics` reads the chain once from the controller's MultibodyPlant (each revolute joint's
fixed pose in its parent body and its axis, and the tool frames S and T on the last link) and then
evaluates N configurations at once: tip poses, shaft axes, RCM errors and the tip's spatial Jacobian, the
same quantities :class:`~lapclip.systems.rcm.kinematics.RcmKinematics` computes one at a time with Drake
(a test compares both). :func:`solve_poses` is a damped Newton iteration, vectorized over configurations,
that puts the tip at a pose per row with one joint held at a given value: the redundant degree of freedom
of the RCM-constrained arm, parameterized by that joint (docs/reference/rcm-math.md). SI units.
"""

from __future__ import annotations

import numpy as np


class BatchKinematics:
    """Tip pose, RCM error and Jacobian of a 7-joint arm + tool for (N, 7) configurations at once.

    Args:
        plant: finalized MultibodyPlant with the arm and the tool (7 positions, revolute joints in order).
        p_WR: (3,) trocar point in W (m).
        shaft_frame, tip_frame: the tool's frames (S on the shaft axis, T at the jaws; same axes).
    """

    def __init__(self, plant, p_WR, shaft_frame: str = "clip_shaft", tip_frame: str = "clip_tip"):
        from pydrake.multibody.tree import JointIndex

        if plant.num_positions() != 7:
            raise ValueError(f"BatchKinematics needs a 7-joint arm plant, got {plant.num_positions()} positions")
        joints = [plant.get_joint(JointIndex(i)) for i in range(plant.num_joints())]
        revolute = [j for j in joints if j.num_positions() == 1]
        if len(revolute) != 7 or any(j.position_start() != k for k, j in enumerate(revolute)):
            raise ValueError("BatchKinematics needs 7 revolute joints with positions in chain order")
        self._A = np.zeros((7, 4, 4))
        for k, j in enumerate(revolute):
            axis = np.asarray(j.revolute_axis(), float)
            X_c = j.frame_on_child().GetFixedPoseInBodyFrame().GetAsMatrix4()
            if not np.allclose(axis, (0.0, 0.0, 1.0)) or not np.allclose(X_c, np.eye(4)):
                raise ValueError(f"{j.name()}: BatchKinematics needs joint axes along z and child frames at "
                                 "the body origin")
            self._A[k] = j.frame_on_parent().GetFixedPoseInBodyFrame().GetAsMatrix4()
        ctx = plant.CreateDefaultContext()
        last = revolute[-1].frame_on_child().body().body_frame()
        self.X_LS = plant.GetFrameByName(shaft_frame).CalcPose(ctx, last).GetAsMatrix4()
        self.X_LT = plant.GetFrameByName(tip_frame).CalcPose(ctx, last).GetAsMatrix4()
        self.p_WR = np.asarray(p_WR, float).copy()
        _native_newton()  # loaded now (with torch: ~1 s once per process), not in the first plan

    def frames(self, Q: np.ndarray, axes: bool = False):
        """Last link pose X_WL (N, 4, 4) of Q (N, 7); with ``axes`` also each joint's axis z_i and origin
        o_i in W, (N, 7, 3) each."""
        Q = np.atleast_2d(np.asarray(Q, float))
        N = len(Q)
        c, s = np.cos(Q)[:, :, None], np.sin(Q)[:, :, None]
        # M_k = A_k Rz(q_k) for every joint at once: Rz mixes A_k's first two columns and keeps the others
        # (the joint's axis and origin), so X_k = X_k-1 M_k is one product per joint.
        A = self._A
        M = np.empty((N, 7, 4, 4))
        M[..., 0] = c * A[:, :, 0] + s * A[:, :, 1]
        M[..., 1] = c * A[:, :, 1] - s * A[:, :, 0]
        M[..., 2:] = A[:, :, 2:]
        X = M[:, 0]
        if axes:
            z = np.empty((N, 7, 3))
            o = np.empty((N, 7, 3))
            z[:, 0], o[:, 0] = X[:, :3, 2], X[:, :3, 3]
        for k in range(1, 7):
            X = X @ M[:, k]
            if axes:
                z[:, k], o[:, k] = X[:, :3, 2], X[:, :3, 3]
        return (X, z, o) if axes else X

    def tip_poses(self, Q: np.ndarray):
        """(R_WT (N, 3, 3), p_WT (N, 3), RCM error (N,) m) of Q (N, 7)."""
        return self._tip_of(self.frames(Q))

    def _tip_of(self, X_WL):
        X_WT = X_WL @ self.X_LT
        X_WS = X_WL @ self.X_LS
        n = X_WS[:, :3, 2]
        d = self.p_WR - X_WS[:, :3, 3]
        lam = np.einsum("ij,ij->i", d, n)
        e = d - lam[:, None] * n
        return X_WT[:, :3, :3], X_WT[:, :3, 3], np.linalg.norm(e, axis=1)

    def tip_and_jacobian(self, Q: np.ndarray):
        """(R_WT (N, 3, 3), p_WT (N, 3), J_T (N, 6, 7) rows [w; v] in W) of Q (N, 7)."""
        X, z, o = self.frames(Q, axes=True)
        X_WT = X @ self.X_LT
        p = X_WT[:, :3, 3]
        r = p[:, None, :] - o                          # (N, 7, 3)
        Jt = np.empty((len(X), 6, 7))
        Jt[:, 0], Jt[:, 1], Jt[:, 2] = z[:, :, 0], z[:, :, 1], z[:, :, 2]
        Jt[:, 3] = z[:, :, 1] * r[:, :, 2] - z[:, :, 2] * r[:, :, 1]
        Jt[:, 4] = z[:, :, 2] * r[:, :, 0] - z[:, :, 0] * r[:, :, 2]
        Jt[:, 5] = z[:, :, 0] * r[:, :, 1] - z[:, :, 1] * r[:, :, 0]
        return X_WT[:, :3, :3], p, Jt


def rotation_errors(R_A: np.ndarray, R_D: np.ndarray) -> np.ndarray:
    """(N, 3) rotation vectors w (in W) with exp([w]) R_A = R_D, for (N, 3, 3) stacks; |w| accurate below
    about 3 rad (beyond, a direction that still reduces the error: Newton steps are limited)."""
    R = R_D @ np.swapaxes(R_A, 1, 2)
    v = np.stack((R[:, 2, 1] - R[:, 1, 2], R[:, 0, 2] - R[:, 2, 0], R[:, 1, 0] - R[:, 0, 1]), axis=1)
    c = np.clip((R[:, 0, 0] + R[:, 1, 1] + R[:, 2, 2] - 1.0) * 0.5, -1.0, 1.0)
    angle = np.arccos(c)
    s = np.sin(angle)
    f = np.where(s > 1e-9, angle / (2.0 * np.maximum(s, 1e-9)), 0.5)
    return v * np.minimum(f, 10.0)[:, None]


def _native_newton():
    """The native kernels' solve_poses, or None (not built or turned off: systems/native)."""
    from lapclip.systems.native import kernels

    module = kernels()
    return getattr(module, "solve_poses", None)


def solve_poses(kin: BatchKinematics, Q0: np.ndarray, R_d: np.ndarray, p_d: np.ndarray, joint: int,
                value: np.ndarray, *, iterations: int = 8, tol_m: float = 1e-7, tol_rad: float = 1e-6,
                max_step: float = 0.3, damping: float = 1e-9, give_up_after: int = 3, give_up_error: float = 0.02,
                tangents: bool = False, groups: np.ndarray | None = None, step_tol: float = 0.0,
                give_up_stalled: bool = False, native: bool = True):
    """Damped Newton from Q0 (N, 7) to the tip poses (R_d (N, 3, 3), p_d (N, 3)) with joint ``joint`` held
    at ``value`` (N,) (``joint`` -1: none held, minimum-norm steps; no tangents then). Returns (Q (N, 7),
    converged (N,) bool, position error (N,) m, rotation error (N,) rad)
    and, with ``tangents``, the self-motion tangent at each converged row (N, 7): the joint velocity that
    keeps the tip pose with a unit rate of the held joint (NaN where not converged).

    Rows are independent; a row stops once it has converged, or when after ``give_up_after`` steps its
    error (m or rad) is still above ``give_up_error`` (Newton is not converging there; with
    ``give_up_stalled`` also when the error fell by less than a tenth in the last step). Each step's joint
    change is limited to ``max_step`` rad; a ``damping`` above 1e-8 makes the step a damped least-squares
    one (for seeds far from any solution). With ``groups`` (N,) ints, a group's rows all stop once one
    of them has converged (a question of existence). With ``step_tol`` (rad), a row whose Newton step is
    smaller counts as converged after that step (its error is then of the order of the step squared).

    With ``native`` (and the kernels built, systems/native) the same iteration runs in C++: the same rows
    converge, to the same values to rounding (tests/test_rcm_native.py); ``native=False``: numpy always."""
    newton = _native_newton() if native else None
    if newton is not None:
        Q0 = np.ascontiguousarray(Q0, float)
        N = len(Q0)
        Q, conv, e_p, e_r, T = newton(
            kin._A, kin.X_LT, Q0, np.ascontiguousarray(R_d, float), np.ascontiguousarray(p_d, float), int(joint),
            np.ascontiguousarray(np.broadcast_to(np.asarray(value, float), (N,))), int(iterations), float(tol_m),
            float(tol_rad), float(max_step), float(damping), int(give_up_after), float(give_up_error),
            bool(tangents), None if groups is None else np.asarray(groups, np.int64), float(step_tol),
            bool(give_up_stalled))
        return (Q, conv, e_p, e_r, T) if tangents else (Q, conv, e_p, e_r)
    Q = np.array(Q0, float)
    N = len(Q)
    value = np.broadcast_to(np.asarray(value, float), (N,))
    done = np.zeros(N, bool)
    conv = np.zeros(N, bool)
    e_p = np.full(N, np.inf)
    e_r = np.full(N, np.inf)
    T = np.full((N, 7), np.nan) if tangents else None
    sel = np.arange(7) == joint
    eye = damping * np.eye(7)
    for it in range(iterations + 1):
        idx = np.flatnonzero(~done)
        if len(idx) == 0:
            break
        every = len(idx) == N
        R, p, Jt = kin.tip_and_jacobian(Q if every else Q[idx])
        w = rotation_errors(R, R_d if every else R_d[idx])
        dp = (p_d if every else p_d[idx]) - p
        ep, er = np.linalg.norm(dp, axis=1), np.linalg.norm(w, axis=1)
        before = e_p[idx] + e_r[idx]
        e_p[idx], e_r[idx] = ep, er
        ok = (ep < tol_m) & (er < tol_rad)
        if joint >= 0:
            ok &= np.abs(Q[idx, joint] - value[idx]) < 1e-9
            A = np.empty((len(idx), 7, 7))
            A[:, :6] = Jt
            A[:, 6] = sel
        else:
            A = Jt
        if tangents and ok.any():
            e7 = np.zeros((int(ok.sum()), 7, 1))
            e7[:, 6] = 1.0
            T[idx[ok]] = np.linalg.solve(A[ok] + eye, e7)[:, :, 0]
        conv[idx[ok]] = True
        done[idx[ok]] = True
        if groups is not None and ok.any():      # one solution per group is enough: the rest stop
            done |= np.isin(groups, groups[idx[ok]])
        stuck = ~ok & (it >= give_up_after) & ((ep > give_up_error) | (er > give_up_error))
        if give_up_stalled:          # ... or its error fell by less than a tenth in the last step
            stuck |= ~ok & (it >= give_up_after) & (ep + er > 0.9 * before)
        done[idx[stuck]] = True
        go = ~ok & ~stuck
        if it == iterations or not go.any():
            break
        g = idx[go]
        if joint < 0:               # no joint held: the minimum-norm damped least-squares step
            r = np.concatenate((w[go], dp[go]), axis=1)
            At = np.swapaxes(A[go], 1, 2)
            dq = (At @ np.linalg.solve(A[go] @ At + damping * np.eye(6), r[:, :, None]))[:, :, 0]
        elif damping > 1e-8:        # damped least squares (Levenberg-Marquardt): robust far from a solution
            r = np.concatenate((w[go], dp[go], (value[g] - Q[g, joint])[:, None]), axis=1)
            At = np.swapaxes(A[go], 1, 2)
            dq = np.linalg.solve(At @ A[go] + eye, At @ r[:, :, None])[:, :, 0]
        else:
            r = np.concatenate((w[go], dp[go], (value[g] - Q[g, joint])[:, None]), axis=1)
            dq = np.linalg.solve(A[go] + eye, r[:, :, None])[:, :, 0]
        big = np.max(np.abs(dq), axis=1)
        dq *= np.minimum(1.0, max_step / np.maximum(big, 1e-12))[:, None]
        Q[g] += dq
        if step_tol > 0.0 and joint >= 0:
            # A Newton step this small leaves an error of its square: converged without another evaluation
            # (the tangent from this step's matrix).
            fin = big < step_tol
            if fin.any():
                gf = g[fin]
                conv[gf] = done[gf] = True
                if tangents:
                    e7 = np.zeros((len(gf), 7, 1))
                    e7[:, 6] = 1.0
                    T[gf] = np.linalg.solve(A[go][fin] + eye, e7)[:, :, 0]
    if tangents:
        return Q, conv, e_p, e_r, T
    return Q, conv, e_p, e_r
