"""One vessel's target region -> skeleton -> surface spline -> centreline spline -> clip targets.

Works in the camera frame C (where the points arrive and where viewing rays start at the origin) and
expresses the result in W through X_WC.

Surface-to-centreline correction. The camera sees a vessel's upper surface only, so the skeleton
(the centroid of the visible cross-sections) lies between the surface and the centreline, offset
towards the camera. The centre is displaced from it along the viewing ray projected onto the
vessel's normal plane, ``v_perp = normalise(v - (v . t) t)`` with ``v`` the unit ray from the camera
centre through the node and ``t`` the spline tangent there. Modes (``LocalizerConfig.surface_correction``):

* "view": the offset delta in [0, r] (r = ``vessel_radius_m``) is fitted to the region's points: the
  delta minimising ``sum_i (|q_i - delta v_perp,i| - r)^2``, where ``q_i`` is point i's offset from its
  foot on the surface spline, i.e. the points lie on a tube of radius r around the corrected curve
  (grid search on 41 values then a parabolic refinement). For a fully visible upper half circle it is
  2r/pi; voxelisation and grazing rays make it smaller, occlusion larger, hence the fit.
* "view_fixed": delta = 2r/pi (the centroid of a visible half circle).
* "none": no correction; the targets lie on the surface skeleton.

Every target carries a flag saying which correction was applied and by how much.
"""

from __future__ import annotations

import logging
import time
from dataclasses import dataclass, field

import numpy as np
from pydrake.math import RigidTransform

from lapclip.systems.localizer.config import LocalizerConfig
from lapclip.systems.localizer.skeleton import Skeleton, extract_skeleton
from lapclip.systems.localizer.spline import VesselSpline, fit_vessel_spline
from lapclip.systems.localizer.targets import make_targets
from lapclip.systems.types import ClipTarget, VesselStatus

log = logging.getLogger(__name__)

SURFACE_CORRECTIONS = ("view", "view_fixed", "none")


@dataclass
class VesselLocalization:
    """Result for one vessel.

    Attributes:
        vessel: vessel name.
        spline_C / spline_W: centreline spline (after the surface correction) in C / W, or None.
        surface_spline_C: spline through the surface skeleton (no correction), frame C, or None; this is
            what the paper's reference/prediction chamfer compares.
        targets: the targets (NaN-filled when not found).
        status: VesselStatus (found, n_points, residual_m = RMS node-to-spline distance, reason).
        correction_m: applied surface-to-centre offset (0 for "none", NaN when not found).
        skeleton: the Skeleton (nodes in C), for display and debugging.
        elapsed_s: wall time of skeleton + fit + targets.
    """

    vessel: str
    spline_C: VesselSpline | None
    spline_W: VesselSpline | None
    surface_spline_C: VesselSpline | None
    targets: list[ClipTarget]
    status: VesselStatus
    correction_m: float = float("nan")
    skeleton: Skeleton | None = None
    elapsed_s: float = 0.0
    notes: tuple[str, ...] = field(default_factory=tuple)


def validate_config(config: LocalizerConfig) -> None:
    """Raise ValueError (one line) for an unusable configuration."""
    if config.surface_correction not in SURFACE_CORRECTIONS:
        raise ValueError(f"localizer.surface_correction must be one of {SURFACE_CORRECTIONS}, "
                         f"got {config.surface_correction!r}")
    if len(config.course_W) != 3 or not np.linalg.norm(config.course_W) > 0:
        raise ValueError(f"localizer.course_W must be a non-zero 3-vector, got {config.course_W}")
    if len(config.p_WR) != 3 or not np.all(np.isfinite(config.p_WR)):
        raise ValueError(f"localizer.p_WR must be a finite 3-vector, got {config.p_WR}")
    if any(not 0.0 <= f <= 1.0 for f in config.fractions):
        raise ValueError(f"localizer.fractions must lie in [0, 1], got {config.fractions}")
    if config.min_points < 4:
        raise ValueError(f"localizer.min_points must be >= 4, got {config.min_points}")
    if config.vessel_radius_m < 0 or config.smoothing_per_point_m2 < 0:
        raise ValueError("localizer.vessel_radius_m and smoothing_per_point_m2 must be >= 0")


def _view_perp(spline_C: VesselSpline, s: np.ndarray, p_C: np.ndarray) -> np.ndarray:
    """(K, 3) unit viewing rays through p_C (K, 3) projected off the spline tangent at s (K,)."""
    v = p_C / np.linalg.norm(p_C, axis=1, keepdims=True)
    t = spline_C.tangent(s)
    vp = v - np.sum(v * t, axis=1, keepdims=True) * t
    return vp / np.maximum(np.linalg.norm(vp, axis=1, keepdims=True), 1e-12)


def fit_surface_offset(surface_C: VesselSpline, points_C: np.ndarray, radius: float) -> float:
    """Fitted offset delta in [0, radius] from the surface skeleton to the centreline (module doc)."""
    if radius <= 0 or len(points_C) == 0:
        return 0.0
    s, foot, _ = surface_C.closest(points_C, newton_steps=3)
    q = points_C - foot
    vp = _view_perp(surface_C, s, foot)
    deltas = np.linspace(0.0, radius, 41)
    r = np.linalg.norm(q[None, :, :] - deltas[:, None, None] * vp[None], axis=2)  # (41, N)
    cost = np.sum((r - radius) ** 2, axis=1)
    j = int(np.argmin(cost))
    if 0 < j < len(deltas) - 1:  # parabolic refinement through the neighbours
        c0, c1, c2 = cost[j - 1], cost[j], cost[j + 1]
        den = c0 - 2 * c1 + c2
        h = deltas[1] - deltas[0]
        if den > 0:
            return float(np.clip(deltas[j] + 0.5 * h * (c0 - c2) / den, 0.0, radius))
    return float(deltas[j])


def localize_vessel(points_C: np.ndarray, X_WC: RigidTransform, vessel: str,
                    config: LocalizerConfig | None = None, radius_m: float | None = None) -> VesselLocalization:
    """Localize one vessel from its target-region points. Never raises for bad points.

    Args:
        points_C: (N, 3) region points in the camera frame C, metres (may hold NaN; N may be 0).
        X_WC: camera pose in W.
        vessel: "cystic_duct" or "cystic_artery".
        config: settings (validated by the caller; see validate_config).
        radius_m: vessel radius for the correction; default ``config.vessel_radius_m``.
    Returns:
        VesselLocalization; ``status.reason`` says why nothing was found.
    """
    config = config or LocalizerConfig()
    t0 = time.perf_counter()
    radius = config.vessel_radius_m if radius_m is None else float(radius_m)
    fractions = list(config.fractions)
    p_WR = np.asarray(config.p_WR, float)
    course_W = np.asarray(config.course_W, float)
    course_C = X_WC.rotation().inverse().multiply(course_W / np.linalg.norm(course_W))
    pts = np.asarray(points_C, dtype=np.float64).reshape(-1, 3) if np.size(points_C) else np.zeros((0, 3))

    def not_found(reason: str, n: int, skeleton=None) -> VesselLocalization:
        return VesselLocalization(vessel, None, None, None, make_targets(None, vessel, fractions, p_WR, 0.0),
                                  VesselStatus(vessel, False, n, float("nan"), f"{vessel}: {reason}"),
                                  skeleton=skeleton, elapsed_s=time.perf_counter() - t0)

    sk = extract_skeleton(pts, config.skeleton, config.min_points)
    n = len(sk.points)
    if not sk.ok:
        return not_found(sk.reason, n, sk)
    try:
        surface = fit_vessel_spline(sk.nodes, config.smoothing_per_point_m2, "C", course_C)
        mode = config.surface_correction
        if mode == "none" or radius <= 0:
            delta, spline_C = 0.0, surface
            corr_flag = "surface skeleton, not corrected to the centreline"
        else:
            delta = (fit_surface_offset(surface, sk.points, radius) if mode == "view"
                     else 2.0 * radius / np.pi)
            s_nodes, foot, _ = surface.closest(sk.nodes, newton_steps=3)
            moved = foot + delta * _view_perp(surface, s_nodes, foot)
            spline_C = fit_vessel_spline(moved, config.smoothing_per_point_m2, "C", course_C)
            corr_flag = f"corrected to the centreline by {delta * 1e3:.2f} mm along the view ({mode})"
        spline_W = spline_C.transformed(X_WC, "W")
        if not (np.isfinite(spline_W.length) and spline_W.length > 0):
            raise ValueError("degenerate spline")
    except (ValueError, RuntimeError, FloatingPointError, np.linalg.LinAlgError) as e:
        return not_found(f"spline fit failed ({e})", n, sk)
    targets = make_targets(spline_W, vessel, fractions, p_WR, config.min_clip_angle_rad, (corr_flag,))
    notes = sk.notes + ((f"skeleton by {sk.method}",) if sk.method != "laplacian" else ())
    status = VesselStatus(vessel, True, n, surface.residual_m, "")
    return VesselLocalization(vessel, spline_C, spline_W, surface, targets, status, delta, sk,
                              time.perf_counter() - t0, notes)
