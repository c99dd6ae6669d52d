"""ptsd task space about a remote centre of motion (RCM): pure numpy maths.

ptsd = (pan, tilt, spin, depth) in radians and metres (the LapGym / sofa_env convention, converted to SI;
no degrees or millimetres in here). All quantities are expressed in the RCM frame R unless a name says
otherwise (``X_WR`` is the pose of R in the world W).

Notes:
    - Tool orientation: ``R_RT = Rx(tilt) @ Ry(pan) @ Rz(spin)``.
    - Shaft axis (unit, in R): ``u = R_RT @ e_z = (sin p, -sin t cos p, cos t cos p)``.
    - Tip position: ``p_RT = R_RT @ (depth * e_z + o_T)``, with ``o_T`` an optional tool offset (in the
      tip frame T; zero for a tip on the shaft axis). With ``o_T = 0`` spin rolls about the shaft and
      does not move the tip.
    - Tip twist (in R) for rates ``ptsd_dot``: ``omega = tdot e_x + pdot a_y + sdot u`` with
      ``a_y = Rx(t) e_y = (0, cos t, sin t)``, and ``v = omega x p_RT + ddot u``.
    - The inverse map uses ``atan2`` so a target on the RCM z axis is regular; at ``|pan| = 90 deg``
      tilt is undefined (the shaft lies along R's x axis) and a reference tilt is kept instead.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from lapclip.systems.geometry import rot_x, rot_y, rot_z

PTSD_NAMES = ("pan", "tilt", "spin", "depth")


def skew(w: np.ndarray) -> np.ndarray:
    """(3, 3) cross-product matrix: ``skew(a) @ b == cross(a, b)``."""
    return np.array([[0.0, -w[2], w[1]], [w[2], 0.0, -w[0]], [-w[1], w[0], 0.0]])


@dataclass
class PtsdLimits:
    """Box limits on ptsd (rad, rad, rad, m). Defaults suit a trocar with a ~60 deg cone and the clip
    applier's 0.33 m shaft."""

    # Pan range (rad).
    pan_min: float = -1.0
    pan_max: float = 1.0
    # Tilt range (rad).
    tilt_min: float = -1.0
    tilt_max: float = 1.0
    # Spin range (rad); wider than 2 pi is useless, the solver picks the nearest equivalent spin.
    spin_min: float = -np.pi
    spin_max: float = np.pi
    # Depth range (m) of the tip beyond the RCM along the shaft.
    depth_min: float = 0.0
    depth_max: float = 0.30

    def lower(self) -> np.ndarray:
        return np.array([self.pan_min, self.tilt_min, self.spin_min, self.depth_min])

    def upper(self) -> np.ndarray:
        return np.array([self.pan_max, self.tilt_max, self.spin_max, self.depth_max])

    def violation(self, ptsd: np.ndarray) -> str:
        """Empty string when ``ptsd`` (4,) is within the limits, else a one-line reason (in deg / mm)."""
        ptsd = np.asarray(ptsd, float)
        if ptsd.shape != (4,) or not np.all(np.isfinite(ptsd)):
            return f"ptsd must be 4 finite numbers, got {ptsd!r}"
        lo, hi = self.lower(), self.upper()
        for i, name in enumerate(PTSD_NAMES):
            if ptsd[i] < lo[i] - 1e-9 or ptsd[i] > hi[i] + 1e-9:
                scale, unit = (1e3, "mm") if name == "depth" else (180.0 / np.pi, "deg")
                return (f"{name} {ptsd[i] * scale:.1f} {unit} outside "
                        f"[{lo[i] * scale:.1f}, {hi[i] * scale:.1f}] {unit}")
        return ""


def ptsd_to_rotation(ptsd: np.ndarray) -> np.ndarray:
    """R_RT (3, 3) for ptsd (4,)."""
    pan, tilt, spin = ptsd[0], ptsd[1], ptsd[2]
    return rot_x(tilt) @ rot_y(pan) @ rot_z(spin)


def shaft_axis(pan: float, tilt: float) -> np.ndarray:
    """Unit shaft axis u (3,) in R."""
    return np.array([np.sin(pan), -np.sin(tilt) * np.cos(pan), np.cos(tilt) * np.cos(pan)])


def ptsd_to_pose(ptsd: np.ndarray, offset_T: np.ndarray | None = None) -> tuple[np.ndarray, np.ndarray]:
    """Tip pose in R for ptsd (4,): returns (R_RT (3, 3), p_RT (3,), metres).

    Args:
        ptsd: (pan, tilt, spin, depth), rad and m.
        offset_T: optional (3,) tip offset from the shaft point at ``depth``, in T (m).
    """
    ptsd = np.asarray(ptsd, float)
    R_RT = ptsd_to_rotation(ptsd)
    d = np.array([0.0, 0.0, ptsd[3]])
    if offset_T is not None:
        d = d + np.asarray(offset_T, float)
    return R_RT, R_RT @ d


def ptsd_jacobian(ptsd: np.ndarray, offset_T: np.ndarray | None = None) -> np.ndarray:
    """(6, 4) map from ptsd rates to the tip's spatial velocity in R, rows [omega; v].

    ``V_RT = ptsd_jacobian(ptsd) @ ptsd_dot`` (rad/s and m/s in R). Rotate both halves by R_WR for W.
    """
    ptsd = np.asarray(ptsd, float)
    pan, tilt = ptsd[0], ptsd[1]
    _, p = ptsd_to_pose(ptsd, offset_T)
    u = shaft_axis(pan, tilt)
    e_x = np.array([1.0, 0.0, 0.0])
    a_y = np.array([0.0, np.cos(tilt), np.sin(tilt)])
    J = np.zeros((6, 4))
    for i, w in enumerate((a_y, e_x, u)):   # columns: pan, tilt, spin
        J[:3, i] = w
        J[3:, i] = np.cross(w, p)
    J[3:, 3] = u
    return J


def ptsd_rates_to_twist(ptsd: np.ndarray, ptsd_dot: np.ndarray,
                        offset_T: np.ndarray | None = None) -> np.ndarray:
    """Tip spatial velocity (6,) [omega; v] in R from ptsd rates (4,)."""
    return ptsd_jacobian(ptsd, offset_T) @ np.asarray(ptsd_dot, float)


def twist_to_ptsd_rates(ptsd: np.ndarray, V_RT: np.ndarray,
                        offset_T: np.ndarray | None = None) -> np.ndarray:
    """Least-squares ptsd rates (4,) for a tip twist (6,) [omega; v] in R.

    A twist that the RCM allows is reproduced exactly; other twists are projected. At |pan| = 90 deg the
    tilt and spin columns coincide and the minimum-norm rates are returned.
    """
    J = ptsd_jacobian(ptsd, offset_T)
    return np.linalg.lstsq(J, np.asarray(V_RT, float), rcond=1e-9)[0]


def wrap_angle(a: float, ref: float = 0.0) -> float:
    """``a`` shifted by a multiple of 2 pi into (ref - pi, ref + pi]."""
    return ref + (a - ref + np.pi) % (2.0 * np.pi) - np.pi


def _pan_tilt_for_direction(w: np.ndarray, p: np.ndarray, tilt_ref: float, sing_tol: float):
    """(pan, tilt) with Rx(tilt) Ry(pan) w = p, for |w| = |p| (both (3,))."""
    # Ry(pan) w keeps w_y; need Rx(tilt)^T p to have y component w_y:
    #   cos t p_y + sin t p_z = w_y  ->  r cos(t - phi) = w_y, r = |(p_y, p_z)|, phi = atan2(p_z, p_y).
    r = np.hypot(p[1], p[2])
    if r < sing_tol * max(np.linalg.norm(p), 1e-12):
        tilt = tilt_ref                              # shaft along R's x axis: tilt undefined
    else:
        phi = np.arctan2(p[2], p[1])
        c = np.clip(w[1] / r, -1.0, 1.0)
        best = None
        for t in (phi + np.arccos(c), phi - np.arccos(c)):
            t = wrap_angle(t, 0.0)
            pan = _pan_for(w, rot_x(t).T @ p)
            key = (round(abs(pan), 9), abs(wrap_angle(t - tilt_ref, 0.0)))   # smallest |pan| branch
            if best is None or key < best[0]:
                best = (key, t)
        tilt = best[1]
    return float(_pan_for(w, rot_x(tilt).T @ p)), float(tilt)


def _pan_for(w: np.ndarray, q: np.ndarray) -> float:
    """pan with Ry(pan) w = q (in the z-x plane): x' = c w_x + s w_z, z' = -s w_x + c w_z."""
    return float(np.arctan2(w[2] * q[0] - w[0] * q[2], w[0] * q[0] + w[2] * q[2]))


def pose_to_ptsd(R_RT: np.ndarray, p_RT: np.ndarray, offset_T: np.ndarray | None = None,
                 ptsd_ref: np.ndarray | None = None, sing_tol: float = 1e-6,
                 iterations: int = 30) -> tuple[np.ndarray, float]:
    """Nearest ptsd (4,) for a desired tip pose in R; returns (ptsd, shaft misalignment angle, rad).

    Position is matched exactly (the tip must lie at ``p_RT``); the shaft direction is then fixed by the
    RCM, and spin is chosen to best match the target's roll (its x axis projected onto the plane
    normal to the shaft). The misalignment is the angle between the target's z axis and the resulting
    shaft axis (0 when the target pose is RCM-consistent).

    Args:
        R_RT: (3, 3) desired tip orientation in R.
        p_RT: (3,) desired tip position in R (m).
        offset_T: optional (3,) tip offset in T (m).
        ptsd_ref: previous ptsd, used for the tilt at the |pan| = 90 deg singularity and to unwrap spin.
        sing_tol: relative distance from the R x axis below which tilt counts as undefined.
        iterations: fixed-point iterations between spin and pan/tilt (only used with a lateral offset).

    Raises:
        ValueError: non-finite input, or a tip closer to the RCM than the offset allows.
    """
    R_RT = np.asarray(R_RT, float)
    p = np.asarray(p_RT, float)
    if not (np.all(np.isfinite(R_RT)) and np.all(np.isfinite(p))):
        raise ValueError("target pose has NaN/inf entries")
    o = np.zeros(3) if offset_T is None else np.asarray(offset_T, float)
    ref = np.zeros(4) if ptsd_ref is None else np.asarray(ptsd_ref, float)
    L = float(np.linalg.norm(p))
    oxy2 = o[0] ** 2 + o[1] ** 2
    if L ** 2 < oxy2 or L < 1e-9:
        raise ValueError(f"tip {L * 1e3:.2f} mm from the RCM: too close for the tool offset")
    depth = np.sqrt(L ** 2 - oxy2) - o[2]
    d = np.array([o[0], o[1], depth + o[2]])         # |d| = L
    spin = ref[2]
    pan, tilt = ref[0], ref[1]
    n_iter = iterations if oxy2 > 0.0 else 2
    for _ in range(n_iter):
        pan, tilt = _pan_tilt_for_direction(rot_z(spin) @ d, p, tilt, sing_tol)
        # Spin: Rz(spin) best matching (Rx Ry)^T R_RT about z.
        M = (rot_x(tilt) @ rot_y(pan)).T @ R_RT
        spin = wrap_angle(float(np.arctan2(M[1, 0] - M[0, 1], M[0, 0] + M[1, 1])), ref[2])
    ptsd = np.array([pan, tilt, spin, depth])
    u = ptsd_to_rotation(ptsd)[:, 2]
    mis = float(np.arccos(np.clip(u @ R_RT[:, 2], -1.0, 1.0)))
    return ptsd, mis
