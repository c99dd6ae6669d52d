"""Tool registration: the clip applier's shaft seen in the cloud against where the believed X_WC puts it.

The robot knows where its shaft is (forward kinematics of the measured joints: the shaft frame S in W, S_z
along the shaft); the believed camera pose ``X_WC`` predicts where that shaft appears in the camera frame C.
The camera sees the true shaft. A cylinder of the shaft's radius fitted to the cloud's points near the
prediction (:func:`fit_shaft`) measures the difference: a pure function of the raw cloud in C, the shaft
pose from the measured joints and the believed X_WC, nothing from a simulator's truth.

One view of a cylinder observes the offset across the shaft (2 directions) and the tilt of its axis, never
the motion along it or the roll about it. Two uses:

- :func:`offset_at` / :func:`correct_target`: the local correction of a target near the tool. The target and
  the tool are measured in the one camera frame, so the camera's pose error cancels but for its rotation
  times the distance between them (0.5 deg over 30 mm: 0.26 mm); the motion along the shaft is not observed
  (and matters least: the jaws are 23 mm long).
- the correction of X_WC (6 directions) from the views of successive captures, with the shaft in different
  directions (systems/calibration/estimate.py; :func:`rebase` makes views predicted with different
  corrections combine).

Frames and units: docs/architecture.md, "Frames and units" (m, rad; C is Drake's camera optical frame).
"""

from __future__ import annotations

import dataclasses
import math
import time
from dataclasses import dataclass, field

import numpy as np
from pydrake.math import RigidTransform

from lapclip.systems.calibration.config import CalibrationConfig
from lapclip.systems.calibration.estimate import _basis
from lapclip.systems.types import _Immutable

_NAN3 = (math.nan, math.nan, math.nan)
MAX_FIT_POINTS = 4000


@dataclass(frozen=True)
class ShaftFit(_Immutable):
    """A cylinder of known radius fitted to a cloud, in the camera frame C.

    Attributes:
        ok: the fit passed its checks; reason: why not ("" when ok).
        point_C: (3,) a point on the fitted axis, m (the foot of the predicted axis point).
        dir_C: (3,) unit axis direction (same sense as the prediction).
        n_points: inliers used; rms_m: their RMS distance from the fitted surface, m.
        span_m: (lo, hi) extent of the inliers along the axis from point_C, m.
        sigma_offset_m: (2,) standard deviations of the axis offset across the shaft at point_C, m.
        sigma_tilt_rad: (2,) standard deviations of the axis tilt, rad.
    """

    ok: bool = False
    reason: str = "not fitted"
    point_C: tuple = _NAN3
    dir_C: tuple = _NAN3
    n_points: int = 0
    rms_m: float = math.nan
    span_m: tuple = (math.nan, math.nan)
    sigma_offset_m: tuple = (math.nan, math.nan)
    sigma_tilt_rad: tuple = (math.nan, math.nan)


def _candidates(points_C, p0, u, s_range, exclude, radius):
    """The points (M, 3) float64 within ``radius`` of the axis stretch p0 + s u, s in s_range, outside the
    ``exclude`` stretches. A box around the stretch first (on the camera's float32 points, NaN never inside)."""
    pts = np.asarray(points_C).reshape(-1, 3)
    ends = np.stack((p0 + s_range[0] * u, p0 + s_range[1] * u))
    lo, hi = ends.min(axis=0) - radius, ends.max(axis=0) + radius
    order = np.argsort(hi - lo)  # the narrowest side of the box first: one pass over the whole cloud
    k = int(order[0])
    pts = pts[(pts[:, k] > lo[k]) & (pts[:, k] < hi[k])]
    for k in order[1:]:
        pts = pts[(pts[:, k] > lo[k]) & (pts[:, k] < hi[k])]
    pts = pts.astype(np.float64)
    v = pts - p0
    s = v @ u
    keep = (s >= s_range[0]) & (s <= s_range[1])
    for a, b in exclude:
        keep &= ~((s >= a) & (s <= b))
    v, s, pts = v[keep], s[keep], pts[keep]
    perp = v - s[:, None] * u
    return pts[np.einsum("ij,ij->i", perp, perp) < radius * radius]


def _vote(xy: np.ndarray, radius: float, search: float, step: float, band: float) -> np.ndarray:
    """The centre (2,) of the circle of ``radius`` through most of the 2D points ``xy`` (M, 2)."""
    g = np.arange(-search, search + 0.5 * step, step)
    cx, cy = np.meshgrid(g, g, indexing="ij")
    centres = np.stack((cx.ravel(), cy.ravel()), axis=1)
    centres = centres[np.linalg.norm(centres, axis=1) <= search].astype(np.float32)
    xy = xy.astype(np.float32)
    r2_lo, r2_hi = max(0.0, radius - band) ** 2, (radius + band) ** 2
    counts = np.empty(len(centres), np.int64)
    for i in range(0, len(centres), 256):
        c = centres[i:i + 256]
        d2 = (xy[None, :, 0] - c[:, 0:1]) ** 2 + (xy[None, :, 1] - c[:, 1:2]) ** 2
        counts[i:i + 256] = np.count_nonzero((d2 > r2_lo) & (d2 < r2_hi), axis=1)
    return centres[int(np.argmax(counts))].astype(np.float64)


def _refine(pts, p0, u, e1, e2, x0, radius, band, iterations=12):
    """Gauss-Newton on (cx, cy, tx, ty): axis point p0 + cx e1 + cy e2, direction ~ u + tx e1 + ty e2."""
    x = np.array([x0[0], x0[1], 0.0, 0.0])
    inl = np.ones(len(pts), bool)
    J = r = None
    for it in range(iterations):
        a = p0 + x[0] * e1 + x[1] * e2
        d = u + x[2] * e1 + x[3] * e2
        d /= np.linalg.norm(d)
        v = pts - a
        perp = v - (v @ d)[:, None] * d
        dist = np.linalg.norm(perp, axis=1)
        res = dist - radius
        if it in (0, 3, 6):
            inl = np.abs(res) < (3 * band if it == 0 else band)
        if np.count_nonzero(inl) < 5:
            return x, inl, None, res
        n = perp[inl] / np.maximum(dist[inl], 1e-12)[:, None]
        s = v[inl] @ d
        # d(dist)/d(c) = -n.e ; d(dist)/d(t) = -(v.d) n.e (small-angle tilt of the direction)
        J = np.stack((-(n @ e1), -(n @ e2), -s * (n @ e1), -s * (n @ e2)), axis=1)
        r = res[inl]
        step, *_ = np.linalg.lstsq(J, -r, rcond=None)
        x = x + step
        if np.linalg.norm(step) < 1e-9:
            break
    return x, inl, J, r


def fit_shaft(points_C: np.ndarray, p0_C: np.ndarray, u_C: np.ndarray, s_range: tuple[float, float],
              config: CalibrationConfig, exclude: tuple = ()) -> ShaftFit:
    """Fits the shaft cylinder to the points near its predicted axis; never raises for bad points.

    Args:
        points_C: (N, 3) raw cloud in C, m (NaN/inf rows ignored).
        p0_C: (3,) a point of the predicted axis in C, m; u_C: (3,) its direction (normalized here).
        s_range: (lo, hi) the stretch of the axis used, m along u_C from p0_C.
        config: CalibrationConfig (radius, search radius, vote and inlier bands, acceptance checks).
        exclude: (lo, hi) stretches along the axis left out (e.g. around the trocar), m.
    Returns:
        ShaftFit (``ok`` False with the reason when too few points, too short, or too rough a fit).
    """
    p0 = np.asarray(p0_C, float).reshape(3)
    u = np.asarray(u_C, float).reshape(3)
    u = u / np.linalg.norm(u)
    c = config
    pts = _candidates(points_C, p0, u, s_range, exclude, c.search_radius_m)
    if len(pts) < c.min_points:
        return ShaftFit(reason=f"shaft: {len(pts)} points near the predicted axis < {c.min_points}")
    e1, e2 = _basis(u)
    v = pts - p0
    xy = np.stack((v @ e1, v @ e2), axis=1)
    # Sub-sample for the vote only (it is a search; the fit uses every point).
    sub = xy[:: max(1, len(xy) // 1500)]
    centre = _vote(sub, c.shaft_radius_m, c.search_radius_m - c.shaft_radius_m, c.vote_step_m, c.vote_band_m)
    # The fit on at most MAX_FIT_POINTS, evenly picked (the extra points change the axis by microns).
    pts = pts[:: max(1, -(-len(pts) // MAX_FIT_POINTS))]
    x, inl, J, r = _refine(pts, p0, u, e1, e2, centre, c.shaft_radius_m, c.inlier_band_m)
    n = int(np.count_nonzero(inl))
    if J is None or n < c.min_points:
        return ShaftFit(reason=f"shaft: {n} points on a {c.shaft_radius_m * 1e3:.1f} mm cylinder < {c.min_points}")
    d = u + x[2] * e1 + x[3] * e2
    d /= np.linalg.norm(d)
    a = p0 + x[0] * e1 + x[1] * e2
    s = (pts[inl] - a) @ d
    span = (float(s.min()), float(s.max()))
    rms = float(np.sqrt(np.mean(r * r)))
    dof = max(1, n - 4)
    var = float(r @ r) / dof
    try:
        cov = var * np.linalg.inv(J.T @ J)
        sig = np.sqrt(np.maximum(np.diag(cov), 0.0))
    except np.linalg.LinAlgError:
        sig = np.full(4, math.nan)
    fit = dict(point_C=tuple(a), dir_C=tuple(d), n_points=n, rms_m=rms, span_m=span,
               sigma_offset_m=(float(sig[0]), float(sig[1])), sigma_tilt_rad=(float(sig[2]), float(sig[3])))
    if span[1] - span[0] < c.min_span_m:
        return ShaftFit(reason=f"shaft: seen over {(span[1] - span[0]) * 1e3:.0f} mm < {c.min_span_m * 1e3:.0f} mm",
                        **fit)
    if rms > c.max_rms_m:
        return ShaftFit(reason=f"shaft: fit RMS {rms * 1e3:.2f} mm > {c.max_rms_m * 1e3:.2f} mm", **fit)
    return ShaftFit(ok=True, reason="", **fit)


@dataclass(frozen=True)
class ToolObservation(_Immutable):
    """One capture's view of the shaft (the ToolRegistration system's ``observation`` output).

    Attributes:
        request: the capture-request counter this capture answered (0: none yet).
        time_s: capture time, s. X_WC: the believed camera pose the prediction used.
        pred_point_C, pred_dir_C: (3,) the predicted axis in C: the shaft frame's origin (jaws' base) and S_z.
        fit: the ShaftFit. elapsed_s: the registration's wall time, s.
        camera: the estimate.CameraCorrection after this view joined the views before (None: none made).
        X_WC_used: the camera pose the capture's cloud and targets are placed with (None: ``X_WC``).
    """

    request: int = 0
    time_s: float = math.nan
    X_WC: RigidTransform = field(default_factory=RigidTransform)
    pred_point_C: tuple = _NAN3
    pred_dir_C: tuple = _NAN3
    fit: ShaftFit = field(default_factory=ShaftFit)
    elapsed_s: float = 0.0
    camera: object = None
    X_WC_used: RigidTransform | None = None

    @property
    def ok(self) -> bool:
        return self.fit.ok

    @property
    def reason(self) -> str:
        return self.fit.reason

    def to_dict(self) -> dict:
        f = self.fit
        return dict(request=self.request, time_s=self.time_s, ok=f.ok, reason=f.reason, n_points=f.n_points,
                    rms_mm=f.rms_m * 1e3, elapsed_ms=self.elapsed_s * 1e3,
                    offset_C_mm=[1e3 * float(v) for v in _offset_C(self, np.asarray(self.pred_point_C))]
                    if f.ok else None)


def observe_tool(points_C: np.ndarray, X_WS: RigidTransform, X_WC: RigidTransform, config: CalibrationConfig,
                 *, p_WR: np.ndarray | None = None, request: int = 0, time_s: float = math.nan) -> ToolObservation:
    """Registers the shaft in one capture.

    Args:
        points_C: (N, 3) the raw cloud in C, m. X_WS: the shaft frame S in W from the measured joints
            (origin at the jaws' base, S_z along the shaft out of its end). X_WC: the believed camera pose.
        config: CalibrationConfig. p_WR: (3,) the trocar point in W (its stretch is left out), or None.
        request, time_s: recorded in the observation.
    Returns:
        ToolObservation (its ``fit.ok`` False with the reason when the shaft is not found).
    """
    t0 = time.perf_counter()
    X_CW = X_WC.inverse()
    p0 = X_CW.multiply(X_WS.translation())
    u = X_CW.rotation().matrix() @ X_WS.rotation().matrix()[:, 2]
    exclude = ()
    if p_WR is not None:
        s_r = float((X_WS.inverse().multiply(np.asarray(p_WR, float)))[2])
        exclude = ((s_r - config.trocar_gap_m, s_r + config.trocar_gap_m),)
    fit = fit_shaft(points_C, p0, u, tuple(config.shaft_stretch_m), config, exclude)
    return ToolObservation(request=int(request), time_s=float(time_s), X_WC=X_WC, pred_point_C=tuple(p0),
                           pred_dir_C=tuple(u), fit=fit, elapsed_s=time.perf_counter() - t0)


def rebase(obs: ToolObservation, X_WC: RigidTransform) -> ToolObservation:
    """The observation as if predicted with the camera pose X_WC instead of ``obs.X_WC`` (the fit, measured
    in C, is unchanged; the predicted axis moves by X_WC^-1 obs.X_WC), so views predicted with different
    corrections combine (estimate.estimate_camera_correction)."""
    X = X_WC.inverse().multiply(obs.X_WC)
    return dataclasses.replace(obs, X_WC=X_WC, pred_point_C=tuple(X.multiply(np.asarray(obs.pred_point_C))),
                               pred_dir_C=tuple(X.rotation().matrix() @ np.asarray(obs.pred_dir_C)))


def shaft_centre_W(obs: ToolObservation) -> np.ndarray:
    """(3,) the middle of the seen stretch of the shaft, in the W of ``obs.X_WC``, m."""
    f = obs.fit
    return obs.X_WC.multiply(np.asarray(f.point_C) + 0.5 * (f.span_m[0] + f.span_m[1]) * np.asarray(f.dir_C))


def _offset_C(obs: ToolObservation, p_C: np.ndarray, max_extrapolation_m: float = math.inf) -> np.ndarray:
    """Measured minus predicted axis at the foot of p_C (3,) in C, across the predicted shaft, m."""
    a_m, u_m = np.asarray(obs.fit.point_C), np.asarray(obs.fit.dir_C)
    a_p, u_p = np.asarray(obs.pred_point_C), np.asarray(obs.pred_dir_C)
    s = float((p_C - a_m) @ u_m)
    lo, hi = obs.fit.span_m
    s = min(max(s, lo - max_extrapolation_m), hi + max_extrapolation_m)
    foot_m = a_m + s * u_m
    foot_p = a_p + float((foot_m - a_p) @ u_p) * u_p
    d = foot_m - foot_p
    return d - float(d @ u_p) * u_p


def offset_at(obs: ToolObservation, p_W: np.ndarray, config: CalibrationConfig) -> np.ndarray:
    """Where the cloud shows the shaft minus where the believed X_WC puts it, near the point p_W (3,) in
    (believed) W, m: (3,) in W, across the shaft (the motion along it is not observed). A target measured in
    the same capture near p_W is off by the same amount: the target is at ``p_W - offset_at(...)``.
    Raises ValueError when the observation has no fit."""
    if not obs.ok:
        raise ValueError(f"no shaft fit: {obs.reason}")
    X_CW = obs.X_WC.inverse()
    d_C = _offset_C(obs, X_CW.multiply(np.asarray(p_W, float).reshape(3)), config.max_extrapolation_m)
    return obs.X_WC.rotation().matrix() @ d_C


def correct_target(X_WT: RigidTransform, obs: ToolObservation | None, config: CalibrationConfig, *,
                   max_m: float, X_WT_from: RigidTransform | None = None) -> tuple[RigidTransform, dict]:
    """The clip pose X_WT corrected by the shaft's offset seen near it (rotation kept).

    Args:
        X_WT: the target as perception measured it (believed W). obs: the ToolObservation of a capture.
        config: CalibrationConfig. max_m: the largest accepted change, m.
        X_WT_from: the pose the change is measured from (default X_WT): the last-millimetre check measures
            from the target already planned.
    Returns:
        (the pose to use, fields for the gate's event: applied, correction_mm (3,) in W, change_mm, reason).
        Refused (no fit, or the change above max_m): X_WT_from (or X_WT) unchanged, with the reason.
    """
    base = X_WT if X_WT_from is None else X_WT_from
    if obs is None:
        return base, dict(applied=False, reason="no tool observation")
    if not obs.ok:
        return base, dict(applied=False, reason=f"not corrected: {obs.reason}")
    d = offset_at(obs, X_WT.translation(), config)
    p_new = X_WT.translation() - d
    change = float(np.linalg.norm(p_new - base.translation()))
    fields = dict(correction_mm=[float(v) * 1e3 for v in -d], change_mm=change * 1e3,
                  fit_rms_mm=obs.fit.rms_m * 1e3, fit_points=obs.fit.n_points)
    if change > max_m:
        return base, dict(applied=False, reason=f"correction {change * 1e3:.2f} mm > {max_m * 1e3:.1f} mm refused",
                          **fields)
    return RigidTransform(X_WT.rotation(), p_new), dict(applied=True, reason="", **fields)
