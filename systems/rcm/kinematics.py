"""Arm kinematics for the RCM controller and planner, from a cached MultibodyPlant context.

One ``SetPositions`` plus one ``CalcJacobianSpatialVelocity`` (shaft frame S) and one pose evaluation per
configuration; the tip Jacobian and the RCM shaft-point Jacobian are derived from S's Jacobian in numpy
(T is rigidly attached to S). The controller calls this at 1 kHz, so the small vector algebra is done on
Python floats and the Jacobian shifts in one matrix product (numpy's per-call overhead dominates here).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
from pydrake.math import RigidTransform
from pydrake.multibody.tree import JacobianWrtVariable

from lapclip.systems.rcm.qp import lateral_basis_of


@dataclass
class RcmState:
    """Kinematic quantities at one configuration (all in W, SI).

    Attributes:
        q: (7,) joint positions (rad).
        R_WT, p_WT: tip orientation (3, 3) and position (3,).
        J_T: (6, 7) tip spatial Jacobian rows [w; v].
        n_W: (3,) shaft axis.
        lam: distance from S to the shaft point P closest to the trocar, along n (m).
        e_W: (3,) lateral RCM error p_C - p_P (m).
        J_P: (3, 7) Jacobian of P (lam held).
        B: (2, 3) lateral basis.
    """

    q: np.ndarray
    R_WT: np.ndarray
    p_WT: np.ndarray
    J_T: np.ndarray
    n_W: np.ndarray
    lam: float
    e_W: np.ndarray
    J_P: np.ndarray
    B: np.ndarray

    @property
    def rcm_error(self) -> float:
        ex, ey, ez = self.e_W.tolist()
        return math.sqrt(ex * ex + ey * ey + ez * ez)


class RcmKinematics:
    """Evaluates :class:`RcmState` for a Panda + clip applier plant with a fixed trocar point.

    Args:
        plant: a finalized MultibodyPlant holding the arm (7 positions; the controller's own plant).
        p_WR: (3,) trocar / RCM point in W (m).
        shaft_frame, tip_frame: frame names on the tool ("clip_shaft", "clip_tip").
    """

    def __init__(self, plant, p_WR, shaft_frame: str = "clip_shaft", tip_frame: str = "clip_tip"):
        self.plant = plant
        self.context = plant.CreateDefaultContext()
        self.frame_S = plant.GetFrameByName(shaft_frame)
        self.frame_T = plant.GetFrameByName(tip_frame)
        self.world = plant.world_frame()
        self.p_WR = np.asarray(p_WR, float).copy()
        X_ST = self.frame_T.CalcPose(self.context, self.frame_S)   # fixed offset (same body)
        self.R_ST = X_ST.rotation().matrix()
        self.p_ST = X_ST.translation().copy()
        self._zero = np.zeros(3)
        self._p_ST_list = self.p_ST.tolist()
        self._G0 = np.zeros((9, 6))
        self._G0[:3, :3] = self._G0[3:6, 3:] = self._G0[6:, 3:] = np.eye(3)
        # Flat indices of the two skew blocks' entries in G (rows 3-5 and 6-8, columns 0-2).
        self._G_idx = np.array([19, 20, 24, 26, 30, 31, 37, 38, 42, 44, 48, 49])
        nq = plant.num_positions()
        if nq != 7:
            raise ValueError(f"RcmKinematics needs a 7-joint arm plant, got {nq} positions")

    @property
    def p_WR(self) -> np.ndarray:
        """(3,) trocar point in W (m)."""
        return self._p_WR

    @p_WR.setter
    def p_WR(self, value):
        self._p_WR = np.asarray(value, float).copy()
        self._p_WR_list = self._p_WR.tolist()

    def X_WT(self, q: np.ndarray) -> RigidTransform:
        """Tip pose in W at q (7,)."""
        self.plant.SetPositions(self.context, q)
        return self.frame_T.CalcPoseInWorld(self.context)

    def _pose_S(self, q: np.ndarray) -> np.ndarray:
        """(3, 4) [R_WS | p_WS] at q (sets the cached context's positions)."""
        self.plant.SetPositions(self.context, q)
        return self.frame_S.CalcPoseInWorld(self.context).GetAsMatrix34()

    def evaluate(self, q: np.ndarray) -> RcmState:
        """All RCM quantities at q (7,).

        One SetPositions, one pose and one Jacobian evaluation; the 3-vector algebra is done on Python
        floats (numpy's per-call overhead dominates at this size) and both Jacobian shifts are one
        (9, 6) x (6, 7) product."""
        R_WT, p_WT, J_T, J_P, B, e, _, lam, n = self.evaluate_raw(q)
        return RcmState(q=np.array(q, float), R_WT=R_WT, p_WT=np.array(p_WT), J_T=J_T, n_W=np.array(n),
                        lam=lam, e_W=e, J_P=J_P, B=B)

    def evaluate_raw(self, q: np.ndarray):
        """:meth:`evaluate` as a tuple, for the 1 kHz controller: (R_WT (3, 3), p_WT (3 floats),
        J_T (6, 7), J_P (3, 7), B (2, 3), e_W (3,), RCM error m, lam, n_W (3 floats))."""
        plant, ctx = self.plant, self.context
        plant.SetPositions(ctx, q)
        M = self.frame_S.CalcPoseInWorld(ctx).GetAsMatrix34()
        J_S = plant.CalcJacobianSpatialVelocity(ctx, JacobianWrtVariable.kV, self.frame_S, self._zero,
                                                self.world, self.world)
        (r00, r01, r02, px), (r10, r11, r12, py), (r20, r21, r22, pz) = M.tolist()
        sx, sy, sz = self._p_ST_list
        # p_SoTo_W = R_WS p_ST; n = R_WS e_z.
        ox = r00 * sx + r01 * sy + r02 * sz
        oy = r10 * sx + r11 * sy + r12 * sz
        oz = r20 * sx + r21 * sy + r22 * sz
        cx, cy, cz = self._p_WR_list
        dx, dy, dz = cx - px, cy - py, cz - pz
        lam = dx * r02 + dy * r12 + dz * r22
        lx, ly, lz = lam * r02, lam * r12, lam * r22
        ex, ey, ez = cx - (px + lx), cy - (py + ly), cz - (pz + lz)
        # [J_T; J_P] = G J_S with G = [[I, 0], [-[p_SoTo_W]x, I], [-[lam n]x, I]] (9, 6): the shifted
        # tip Jacobian and the shaft-point Jacobian in one product.
        G = self._G0.copy()
        G.put(self._G_idx, (oz, -oy, -oz, ox, oy, -ox, lz, -ly, -lz, lx, ly, -lx))
        JJ = G @ J_S
        return (M[:, :3] @ self.R_ST, (px + ox, py + oy, pz + oz), JJ[:6], JJ[6:],
                lateral_basis_of(r02, r12, r22), np.array((ex, ey, ez)),
                math.sqrt(ex * ex + ey * ey + ez * ez), lam, (r02, r12, r22))

    def tip_and_rcm(self, q: np.ndarray):
        """(R_WT (3, 3), p_WT (3,), RCM error m) at q (7,), from one pose evaluation."""
        M = self._pose_S(q)
        R_WS = M[:, :3]
        return R_WS @ self.R_ST, M[:, 3] + R_WS @ self.p_ST, self._rcm_error_of(M)

    def rcm_error(self, q: np.ndarray) -> float:
        """Distance (m) from the trocar point to the shaft axis at q."""
        return self._rcm_error_of(self._pose_S(q))

    def _rcm_error_of(self, M: np.ndarray) -> float:
        (_, _, nx, px), (_, _, ny, py), (_, _, nz, pz) = M.tolist()
        cx, cy, cz = self._p_WR_list
        dx, dy, dz = cx - px, cy - py, cz - pz
        lam = dx * nx + dy * ny + dz * nz
        ex, ey, ez = dx - lam * nx, dy - lam * ny, dz - lam * nz
        return math.sqrt(ex * ex + ey * ey + ez * ez)


def rotation_error(R_WA: np.ndarray, R_WD: np.ndarray) -> np.ndarray:
    """(3,) rotation vector (in W) that takes R_WA to R_WD: exp(skew(w)) R_WA = R_WD, |w| <= pi."""
    R = np.asarray(R_WD, float) @ np.asarray(R_WA, float).T
    w = _rotation_log_floats(R)
    return _rotation_error_near_pi(R) if w is None else np.array(w)


def rotation_error_floats(R_WA: np.ndarray, R_WD: np.ndarray) -> tuple:
    """:func:`rotation_error` as 3 floats (R_WA, R_WD: (3, 3) float arrays)."""
    R = R_WD @ R_WA.T
    w = _rotation_log_floats(R)
    return tuple(_rotation_error_near_pi(R).tolist()) if w is None else w


def _rotation_log_floats(R: np.ndarray):
    """log of the rotation R (3, 3) as 3 floats, or None near pi (and for NaN input)."""
    (a00, a01, a02), (a10, a11, a12), (a20, a21, a22) = R.tolist()
    c = ((a00 + a11 + a22) - 1.0) * 0.5
    if c != c:                     # NaN input
        return None
    c = -1.0 if c < -1.0 else (1.0 if c > 1.0 else c)
    angle = math.acos(c)
    vx, vy, vz = a21 - a12, a02 - a20, a10 - a01
    s = math.sin(angle)
    if s > 1e-6:
        f = angle / (2.0 * s)
        return (vx * f, vy * f, vz * f)
    if angle < 1e-3:
        return (0.5 * vx, 0.5 * vy, 0.5 * vz)
    return None


def _rotation_error_near_pi(R: np.ndarray) -> np.ndarray:
    """Near pi: axis from the symmetric part."""
    c = np.clip((np.trace(R) - 1.0) * 0.5, -1.0, 1.0)
    angle = np.arccos(c)
    Rs = 0.5 * (R + R.T)
    axis = np.sqrt(np.maximum((np.diag(Rs) - c) / (1.0 - c), 0.0))
    k = int(np.argmax(axis))
    for i in range(3):
        if i != k:
            axis[i] = np.copysign(axis[i], Rs[k, i])
    axis /= np.linalg.norm(axis)
    return axis * angle
