"""Clip targets and clip poses on a fitted vessel spline.

The clip applier tip frame T (docs/architecture.md): +z along the shaft, pointing out of the tool end (into
the body); +x across the jaw opening; +y normal to the jaw plane. A vessel is clipped when it runs
along T's y axis. For a target point p on the centreline with unit tangent t (gallbladder neck
onwards) and the trocar point p_WR:

* z = (p - p_WR) / |p - p_WR|: kept exact, so the shaft passes through the trocar (the RCM);
* y = the tangent with its z component removed, normalised: the jaw normal as close to the vessel
  tangent as the shaft direction allows (when the vessel runs across the shaft, y = t exactly);
* x = y cross z (right-handed).

The shaft-to-vessel angle is ``acos(|t . z|)`` (90 deg: the vessel crosses the shaft, ideal); a
target below ``min_clip_angle_rad`` is flagged, and when t is parallel to z the jaw normal is any
perpendicular (flagged as such).
"""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np
from pydrake.math import RigidTransform, RotationMatrix

from lapclip.systems.types import ClipTarget


def clip_rotation(tangent: np.ndarray, shaft: np.ndarray) -> tuple[np.ndarray, float]:
    """Rotation R_WT (3, 3) from the vessel tangent and the shaft direction (module docstring).

    Args:
        tangent: (3,) vessel direction (need not be unit).
        shaft: (3,) shaft direction, from the trocar towards the target (need not be unit).
    Returns:
        (R_WT with columns x, y, z; shaft-to-vessel angle in rad, in [0, pi/2]).
    """
    z = np.asarray(shaft, float) / np.linalg.norm(shaft)
    t = np.asarray(tangent, float) / np.linalg.norm(tangent)
    angle = float(np.arccos(np.clip(abs(float(t @ z)), 0.0, 1.0)))
    y = t - float(t @ z) * z
    ny = np.linalg.norm(y)
    if ny < 1e-9:  # vessel along the shaft: any jaw normal perpendicular to the shaft
        ref = np.array([1.0, 0.0, 0.0]) if abs(z[0]) < 0.9 else np.array([0.0, 1.0, 0.0])
        y = ref - float(ref @ z) * z
        ny = np.linalg.norm(y)
    y = y / ny
    x = np.cross(y, z)
    return np.column_stack([x, y, z]), angle


def nan_target(vessel: str, index: int, fraction: float, flags: tuple[str, ...] = ()) -> ClipTarget:
    """A not-found target: NaN point, tangent and pose translation (shapes stay fixed)."""
    return ClipTarget(vessel=vessel, index=index, fraction=float(fraction), p_W=np.full(3, np.nan),
                      tangent_W=np.full(3, np.nan),
                      X_WT=RigidTransform(RotationMatrix(), np.full(3, np.nan)), found=False, flags=flags)


def target_at(spline_W, vessel: str, index: int, s: float, p_WR: np.ndarray, min_clip_angle_rad: float,
              flags: Sequence[str] = ()) -> ClipTarget:
    """The clip target at arc length s (clamped to the spline) of a spline in W.

    Args:
        spline_W: VesselSpline in W (direction: gallbladder neck onwards).
        vessel, index: identification.
        s: arc length from the spline start, metres.
        p_WR: (3,) trocar point in W.
        min_clip_angle_rad: flag threshold for the shaft-to-vessel angle.
        flags: extra flags to carry (e.g. the surface correction).
    """
    L = spline_W.length
    s_c = float(np.clip(s, 0.0, L))
    flags = list(flags)
    if abs(s_c - s) > 1e-9:
        flags.append(f"clamped to the spline {'start' if s < 0 else 'end'}")
    p = spline_W.point(s_c)
    t = spline_W.tangent(s_c)
    shaft = p - np.asarray(p_WR, float)
    if np.linalg.norm(shaft) < 1e-6:
        return nan_target(vessel, index, s_c / L if L > 0 else float("nan"),
                          tuple(flags) + ("target at the trocar point",))
    R, angle = clip_rotation(t, shaft)
    if angle < min_clip_angle_rad:
        flags.append(f"shaft within {np.degrees(angle):.0f} deg of the vessel "
                     f"(min {np.degrees(min_clip_angle_rad):.0f} deg): too little room to clip")
    return ClipTarget(vessel=vessel, index=index, fraction=s_c / L if L > 0 else float("nan"), p_W=p,
                      tangent_W=t, X_WT=RigidTransform(RotationMatrix(R), p), found=True, flags=tuple(flags))


def make_targets(spline_W, vessel: str, fractions: Sequence[float], p_WR: np.ndarray,
                 min_clip_angle_rad: float, flags: Sequence[str] = ()) -> list[ClipTarget]:
    """Targets at arc-length fractions (not raw spline parameters) of a spline in W; NaN-filled
    targets when ``spline_W`` is None."""
    if spline_W is None:
        return [nan_target(vessel, i, f, tuple(flags)) for i, f in enumerate(fractions)]
    return [target_at(spline_W, vessel, i, f * spline_W.length, p_WR, min_clip_angle_rad, flags)
            for i, f in enumerate(fractions)]
