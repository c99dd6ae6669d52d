"""Scoring a closed clip against the vessel's true centreline (docs/architecture.md "Metrics")."""

from __future__ import annotations

import math

import numpy as np
from pydrake.math import RigidTransform

from lapclip.systems.geometry import subdivide_polyline

# Clip evaluation thresholds (docs/architecture.md "Metrics").
MAX_LATERAL_ERROR_M = 0.75e-3
MAX_ANGLE_ERROR_DEG = 20.0
JAW_HALF_LENGTH_M = 0.0115
# A closed clip's box: across the jaws (T x), along the vessel (T y), along the shaft (T z), m.
CLIP_SIZE_M = (0.0075, 0.0015, 0.009)


def evaluate_clip(X_WT: RigidTransform, centreline_W: np.ndarray) -> dict:
    """Scores a closed clip against the vessel's true centreline.

    The vessel must cross the jaw plane (spanned by T's x and z axes, normal T y) between the jaws.
    lateral error = |(c - p_WT) . x_T| where c is that crossing point; angle error = angle between the
    vessel's tangent at c and T's y axis (0..90 deg). Success: lateral < 0.75 mm, angle < 20 deg and the
    crossing within the jaws' length along the shaft.

    Args:
        X_WT: the tip frame at closing. centreline_W: (M, 3) true centreline in W.
    Returns:
        dict(lateral_error_m, angle_error_rad, angle_error_deg (the same angle, for people), along_shaft_m,
        success, reason).
    """
    R = X_WT.rotation().matrix()
    p = X_WT.translation()
    c = np.asarray(centreline_W, float)
    d = (c - p) @ R[:, 1]
    crossings = np.flatnonzero(np.sign(d[:-1]) * np.sign(d[1:]) <= 0)
    if len(crossings) == 0:
        i = int(np.argmin(np.linalg.norm(c - p, axis=1)))
        return dict(lateral_error_m=float(np.linalg.norm(c[i] - p)), angle_error_rad=float("nan"),
                    angle_error_deg=float("nan"), along_shaft_m=float("nan"), success=False,
                    reason="vessel does not cross the jaw plane")
    best = None
    for i in crossings:
        a, b = c[i], c[i + 1]
        w = d[i] / (d[i] - d[i + 1]) if d[i] != d[i + 1] else 0.0
        x = a + w * (b - a)
        dist = np.linalg.norm(x - p)
        if best is None or dist < best[0]:
            best = (dist, x, (b - a) / max(np.linalg.norm(b - a), 1e-12))
    _, x, tangent = best
    lateral = abs(float((x - p) @ R[:, 0]))
    along = float((x - p) @ R[:, 2])
    angle_rad = math.acos(min(1.0, abs(float(tangent @ R[:, 1]))))
    angle = math.degrees(angle_rad)
    inside = abs(along) <= JAW_HALF_LENGTH_M
    success = lateral < MAX_LATERAL_ERROR_M and angle < MAX_ANGLE_ERROR_DEG and inside
    reason = "" if success else (
        "vessel outside the jaws" if not inside else
        f"lateral error {lateral * 1e3:.2f} mm" if lateral >= MAX_LATERAL_ERROR_M else f"angle {angle:.1f} deg")
    return dict(lateral_error_m=lateral, angle_error_rad=angle_rad, angle_error_deg=angle, along_shaft_m=along,
                success=bool(success), reason=reason)


def diagnose(target, X_WT: RigidTransform, centreline_W: np.ndarray) -> dict:
    """Splits a clip's error: localization (target vs true centreline) and tracking (tip vs target)."""
    if target is None or not np.all(np.isfinite(target.p_W)):
        return {}
    dense = subdivide_polyline(centreline_W, 1e-4)  # nearest vertex: the distance to within 0.05 mm
    return {"target_error_m": float(np.min(np.linalg.norm(dense - target.p_W, axis=1))),
            "tip_error_m": float(np.linalg.norm(X_WT.translation() - target.p_W))}
