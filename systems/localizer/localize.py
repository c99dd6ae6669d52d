"""One vessel's target region -> skeleton -> surface spline -> centreline spline -> clip targets.

Works in the camera frame C (where the points arrive and where viewing rays start at the origin) and
expresses the result in W through X_WC.

Surface-to-centreline correction. The camera sees a vessel's upper surface only, so the skeleton
(the centroid of the visible cross-sections) lies between the surface and the centreline, offset
towards the camera. The centre is displaced from it along the viewing ray projected onto the
vessel's normal plane, ``v_perp = normalise(v - (v . t) t)`` with ``v`` the unit ray from the camera
centre through the node and ``t`` the spline tangent there. Modes (``LocalizerConfig.surface_correction``):

* "tube" (default): a tube of radius r around the corrected curve is fitted to the points: offsets
  along ``v_perp`` and across it (``w = t x v_perp``), each a polynomial of degree ``tube_degree`` in
  the arc length (:func:`fit_tube_offsets`). This also removes a lateral bias of the skeleton where
  the visible arc is uneven (occlusion, drop-outs, voxel aliasing).
* "view": the offset delta in [0, r] (r = ``vessel_radius_m``) is fitted to the region's points so that
  they lie on a tube of radius r around the corrected curve (:func:`fit_surface_offset`). For a fully
  visible upper half circle it is 2r/pi; when only the top of the vessel is seen (a vessel lying on
  the liver, grazing rays dropped) it approaches r, hence the fit.
* "view_fixed": delta = 2r/pi (the centroid of a visible half circle).
* "none": no correction; the targets lie on the surface skeleton.

Every target carries a flag saying which correction was applied and by how much.
"""

from __future__ import annotations

import dataclasses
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

SURFACE_CORRECTIONS = ("tube", "view", "view_fixed", "none")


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
    if config.skeleton.node_source not in ("contracted", "points"):
        raise ValueError(f"localizer.skeleton.node_source must be 'contracted' or 'points', "
                         f"got {config.skeleton.node_source!r}")
    if not 0 <= config.tube_degree <= 6:
        raise ValueError(f"localizer.tube_degree must be in 0..6, got {config.tube_degree}")
    if config.min_points < 4:
        raise ValueError(f"localizer.min_points must be >= 4, got {config.min_points}")
    if config.vessel_radius_m < 0 or config.smoothing_per_point_m2 < 0:
        raise ValueError("localizer.vessel_radius_m and smoothing_per_point_m2 must be >= 0")
    if not config.outlier_m >= 0 or config.outlier_refits < 0:
        raise ValueError(f"localizer.outlier_m and outlier_refits must be >= 0 (0: off), got "
                         f"{config.outlier_m}, {config.outlier_refits}")


def _view_perp(spline_C: VesselSpline, s: np.ndarray, p_C: np.ndarray) -> np.ndarray:
    """(K, 3) unit viewing rays through p_C (K, 3) projected off the spline tangent at s (K,)."""
    v = p_C / np.linalg.norm(p_C, axis=1, keepdims=True)
    t = spline_C.tangent(s)
    vp = v - np.sum(v * t, axis=1, keepdims=True) * t
    return vp / np.maximum(np.linalg.norm(vp, axis=1, keepdims=True), 1e-12)


def fit_surface_offset(surface_C: VesselSpline, points_C: np.ndarray, radius: float) -> float:
    """Fitted offset delta in [0, radius] from the surface skeleton to the centreline (module doc).

    Each point i, with offset (a_i along v_perp, b_i across) from its foot on the surface spline, lies
    on the circle of radius r around the centre when ``delta_i = a_i + sqrt(r^2 - b_i^2)``. Points near
    the silhouette (|b_i| -> r) are ill-conditioned, so delta is the weighted mean of the delta_i of
    points with |b_i| < 0.9 r with weights cos^2(phi_i) = 1 - (b_i / r)^2.
    """
    if radius <= 0 or len(points_C) == 0:
        return 0.0  # (before the feet are computed)
    _, a, b = _frame_offsets(surface_C, points_C)
    return _offset_from(a, b, radius)


def _offset_from(a: np.ndarray, b: np.ndarray, radius: float) -> float:
    """fit_surface_offset from the points' offsets a (along v_perp) and b (across) from their feet."""
    if radius <= 0 or len(a) == 0:
        return 0.0
    ok = np.abs(b) < 0.9 * radius
    if not ok.any():
        return 2.0 * radius / np.pi
    w = 1.0 - (b[ok] / radius) ** 2
    delta_i = a[ok] + np.sqrt(radius * radius - b[ok] ** 2)
    return float(np.clip(np.sum(w * delta_i) / np.sum(w), 0.0, radius))


def _frame_offsets(surface_C: VesselSpline, points_C: np.ndarray):
    """Per point: arc length s, foot, and the offset from the foot along v_perp (a) and across (b)."""
    s, foot, _ = surface_C.closest(points_C, newton_steps=3)
    q = points_C - foot
    vp = _view_perp(surface_C, s, foot)
    across = np.cross(surface_C.tangent(s), vp)
    return s, np.sum(q * vp, axis=1), np.sum(q * across, axis=1)


def _legendre_basis(x: np.ndarray, degree: int) -> np.ndarray:
    """(K, degree + 1) Legendre polynomials at x in [-1, 1]."""
    return np.polynomial.legendre.legvander(np.clip(x, -1.0, 1.0), degree)


def fit_tube_offsets(surface_C: VesselSpline, points_C: np.ndarray, radius: float, degree: int = 3,
                     huber_m: float = 0.0005, iterations: int = 8):
    """Centreline offsets from the surface skeleton by fitting a tube of known radius to the points.

    The centre at arc length s is ``S(s) + alpha(s) v_perp(s) + beta(s) w(s)`` (w = t x v_perp, across
    the view), with alpha and beta Legendre polynomials of ``degree`` in the normalised arc length.
    Gauss-Newton (Levenberg-damped, Huber-reweighted) on the residuals ``|(a_i, b_i) - (alpha, beta)(s_i)|
    - r`` of every point, started from alpha = :func:`fit_surface_offset`, beta = 0. Unlike a single
    view offset this absorbs a skeleton bent by an uneven visible arc (occlusion, drop-outs, voxel
    aliasing). Returns a function s (K,) -> (alpha (K,), beta (K,)) in metres.
    """
    s, a, b = _frame_offsets(surface_C, points_C)
    L = max(surface_C.length, 1e-9)
    B = _legendre_basis(2.0 * s / L - 1.0, degree)  # (N, m)
    m = B.shape[1]
    x = np.zeros(2 * m)
    x[0] = _offset_from(a, b, radius)  # fit_surface_offset's value, from the offsets at hand
    lam = 1e-3
    for _ in range(iterations):
        al, be = B @ x[:m], B @ x[m:]
        da, db = a - al, b - be
        rho = np.maximum(np.hypot(da, db), 1e-9)
        res = rho - radius
        w = np.minimum(1.0, huber_m / np.maximum(np.abs(res), 1e-12))
        J = np.hstack([-(da / rho)[:, None] * B, -(db / rho)[:, None] * B])  # d res / d x
        H = J.T @ (w[:, None] * J)
        g = J.T @ (w * res)
        step = -np.linalg.solve(H + lam * np.diag(np.diag(H) + 1e-12), g)
        x = x + step
        if np.max(np.abs(step)) < 1e-7:
            break
    cx_a, cx_b = x[:m].copy(), x[m:].copy()

    def offsets(s_query):
        Bq = _legendre_basis(2.0 * np.asarray(s_query, float) / L - 1.0, degree)
        return np.clip(Bq @ cx_a, -radius, 2 * radius), np.clip(Bq @ cx_b, -radius, radius)

    return offsets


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

    if not np.isfinite(radius):
        radius = config.vessel_radius_m
    notes_extra: list[str] = []
    sk = extract_skeleton(pts, config.skeleton, config.min_points)
    n = len(sk.points)
    if not sk.ok:
        return not_found(sk.reason, n, sk)
    try:
        surface = fit_vessel_spline(sk.nodes, config.smoothing_per_point_m2, "C", course_C)
        dropped, n_start = 0, len(sk.points)
        for _ in range(config.outlier_refits if config.outlier_m > 0 else 0):
            # A target region is a tube: points farther than outlier_m from the spline are not on it (a
            # rodlet, support rod or tissue the segmentation let in, the other vessel where the two
            # touch); they bend the skeleton towards them. Skeleton and spline again from the rest, until
            # none is that far (a bent first spline keeps some of them near: hence the repeats).
            far = surface.distance(sk.points) > config.outlier_m
            if not far.any() or (~far).sum() < config.min_points or \
                    dropped + far.sum() > config.outlier_max_fraction * n_start:
                break  # (so many points off the spline: the spline, not they, is likely off: keep it)
            sk2 = extract_skeleton(sk.points[~far], config.skeleton, config.min_points)
            if not sk2.ok:
                break
            surface = fit_vessel_spline(sk2.nodes, config.smoothing_per_point_m2, "C", course_C)
            dropped += int(far.sum())
            sk = dataclasses.replace(sk2, notes=sk.notes + sk2.notes)
        if dropped:
            sk = dataclasses.replace(sk, notes=sk.notes + (
                f"{dropped} points farther than {config.outlier_m * 1e3:.1f} mm from the spline left out",))
        mode = config.surface_correction
        if mode == "none" or radius <= 0:
            delta, spline_C = 0.0, surface
            corr_flag = "surface skeleton, not corrected to the centreline"
        elif mode == "tube":
            try:
                offsets = fit_tube_offsets(surface, sk.points, radius, config.tube_degree, config.tube_huber_m)
            except np.linalg.LinAlgError:  # too few points to pin the polynomials: one view offset
                d0 = fit_surface_offset(surface, sk.points, radius)
                offsets = lambda s_q: (np.full(len(s_q), d0), np.zeros(len(s_q)))  # noqa: E731
                notes_extra.append("tube fit singular; single view offset")
            s_n = np.linspace(0.0, surface.length, max(len(sk.nodes), 4))
            foot = surface.point(s_n)
            vp = _view_perp(surface, s_n, foot)
            across = np.cross(surface.tangent(s_n), vp)
            al, be = offsets(s_n)
            moved = foot + al[:, None] * vp + be[:, None] * across
            spline_C = fit_vessel_spline(moved, config.smoothing_per_point_m2, "C", course_C)
            delta = float(np.mean(al))
            corr_flag = (f"corrected to the centreline by a {radius * 1e3:.2f} mm tube fit "
                         f"(mean {delta * 1e3:.2f} mm along the view)")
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
    notes = sk.notes + ((f"skeleton by {sk.method}",) if sk.method != "laplacian" else ()) + tuple(notes_extra)
    status = VesselStatus(vessel, True, n, surface.residual_m, "")
    return VesselLocalization(vessel, spline_C, spline_W, surface, targets, status, delta, sk,
                              time.perf_counter() - t0, notes)
