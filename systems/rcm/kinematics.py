"""Arm kinematics for the RCM controller and planner, from a cached MultibodyPlant context.

One ``SetPositions`` plus one ``CalcJacobianSpatialVelocity`` (shaft frame S) and one pose evaluation per
configuration; the tip Jacobian and the RCM shaft-point Jacobian are derived from S's Jacobian in numpy
(T is rigidly attached to S).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from pydrake.math import RigidTransform
from pydrake.multibody.tree import JacobianWrtVariable

from lapclip.systems.rcm.qp import lateral_basis, rcm_point_error, shaft_point_jacobian, shift_jacobian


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
        return float(np.linalg.norm(self.e_W))


class RcmKinematics:
    """Evaluates :class:`RcmState` for a Panda + clip applier plant with a fixed trocar point.

    Args:
        plant: a finalized MultibodyPlant holding the arm (7 positions; the controller's own plant).
        p_WC: (3,) trocar / RCM point in W (m).
        shaft_frame, tip_frame: frame names on the tool ("clip_shaft", "clip_tip").
    """

    def __init__(self, plant, p_WC, shaft_frame: str = "clip_shaft", tip_frame: str = "clip_tip"):
        self.plant = plant
        self.context = plant.CreateDefaultContext()
        self.frame_S = plant.GetFrameByName(shaft_frame)
        self.frame_T = plant.GetFrameByName(tip_frame)
        self.world = plant.world_frame()
        self.p_WC = np.asarray(p_WC, float).copy()
        X_ST = self.frame_T.CalcPose(self.context, self.frame_S)   # fixed offset (same body)
        self.R_ST = X_ST.rotation().matrix()
        self.p_ST = X_ST.translation().copy()
        self._zero = np.zeros(3)
        nq = plant.num_positions()
        if nq != 7:
            raise ValueError(f"RcmKinematics needs a 7-joint arm plant, got {nq} positions")

    def X_WT(self, q: np.ndarray) -> RigidTransform:
        """Tip pose in W at q (7,)."""
        self.plant.SetPositions(self.context, q)
        return self.frame_T.CalcPoseInWorld(self.context)

    def evaluate(self, q: np.ndarray) -> RcmState:
        """All RCM quantities at q (7,)."""
        plant, ctx = self.plant, self.context
        plant.SetPositions(ctx, q)
        X_WS = self.frame_S.CalcPoseInWorld(ctx)
        J_S = plant.CalcJacobianSpatialVelocity(ctx, JacobianWrtVariable.kV, self.frame_S, self._zero,
                                                self.world, self.world)
        R_WS = X_WS.rotation().matrix()
        p_WS = X_WS.translation()
        n = R_WS[:, 2].copy()
        p_SoTo_W = R_WS @ self.p_ST
        J_T = shift_jacobian(J_S, p_SoTo_W)
        lam, _, e = rcm_point_error(p_WS, n, self.p_WC)
        J_P = shaft_point_jacobian(J_S, lam, n)
        return RcmState(q=np.array(q, float), R_WT=R_WS @ self.R_ST, p_WT=p_WS + p_SoTo_W, J_T=J_T,
                        n_W=n, lam=lam, e_W=e, J_P=J_P, B=lateral_basis(n))

    def tip_and_rcm(self, q: np.ndarray):
        """(R_WT (3, 3), p_WT (3,), RCM error m) at q (7,), from one pose evaluation."""
        self.plant.SetPositions(self.context, q)
        X_WS = self.frame_S.CalcPoseInWorld(self.context)
        R_WS = X_WS.rotation().matrix()
        p_WS = X_WS.translation()
        n = R_WS[:, 2]
        d = self.p_WC - p_WS
        e = d - (d @ n) * n
        return R_WS @ self.R_ST, p_WS + R_WS @ self.p_ST, float(np.sqrt(e @ e))

    def rcm_error(self, q: np.ndarray) -> float:
        """Distance (m) from the trocar point to the shaft axis at q."""
        self.plant.SetPositions(self.context, q)
        X_WS = self.frame_S.CalcPoseInWorld(self.context)
        n = X_WS.rotation().matrix()[:, 2]
        return float(np.linalg.norm(rcm_point_error(X_WS.translation(), n, self.p_WC)[2]))


def rotation_error(R_WA: np.ndarray, R_WD: np.ndarray) -> np.ndarray:
    """(3,) rotation vector (in W) that takes R_WA to R_WD: exp(skew(w)) R_WA = R_WD, |w| <= pi."""
    R = R_WD @ R_WA.T
    c = np.clip((np.trace(R) - 1.0) * 0.5, -1.0, 1.0)
    angle = np.arccos(c)
    v = np.array([R[2, 1] - R[1, 2], R[0, 2] - R[2, 0], R[1, 0] - R[0, 1]])
    s = np.sin(angle)
    if s > 1e-6:
        return v * (angle / (2.0 * s))
    if angle < 1e-3:
        return 0.5 * v
    # Near pi: axis from the symmetric part.
    Rs = 0.5 * (R + R.T)
    axis = np.sqrt(np.maximum((np.diag(Rs) - c) / (1.0 - c), 0.0))
    k = int(np.argmax(axis))
    axis[k] = axis[k]
    for i in range(3):
        if i != k:
            axis[i] = np.copysign(axis[i], Rs[k, i])
    axis /= np.linalg.norm(axis)
    return axis * angle
