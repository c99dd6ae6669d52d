"""The correction of X_WC from the shaft views of a procedure's captures (each a line seen in C).

Every capture sees the shaft as a line: the robot knows where the line is (measured joints), the believed
camera pose predicts where it appears in C, the fit (registration.fit_shaft) measures where it is. One line
observes 4 of the 6 directions of a small motion of C (across the line and its tilt); lines in different
directions observe all six. In a procedure every line passes through the trocar and the directions span a
cone of a few degrees: the motion along the shaft and the roll about it are then seen only weakly, and they
matter least at the targets, which lie near those lines' ends.

:func:`estimate_camera_correction` is the joint least-squares estimate of all views, each equation weighted
by its fit's uncertainty, with a Gaussian prior on the correction (``prior_sigma_m`` / ``prior_sigma_rad``
about the centre of the seen stretches): where the views observe a direction the data decide, where they do
not the prior holds it at the believed pose. So the estimate is usable after the first view (the tilt of the
line corrects the rotation, not only the offset) and improves with each capture, and it says which
directions are observed and how well. A view whose residual stays above ``max_view_residual_m`` after the
fit (a shaft fitted to something else) is left out, the worst first.

Frames and units: docs/architecture.md, "Frames and units" (m, rad; C is Drake's camera optical frame).
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np
from pydrake.math import RigidTransform, RotationMatrix

from lapclip.systems.calibration.config import CalibrationConfig
from lapclip.systems.types import _Immutable

AXES = ("rot_x", "rot_y", "rot_z", "x", "y", "z")


def _basis(u: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Two unit vectors (3,) orthogonal to the unit vector u (3,) and to each other."""
    a = np.array([1.0, 0.0, 0.0]) if abs(u[0]) < 0.9 else np.array([0.0, 1.0, 0.0])
    e1 = np.cross(u, a)
    e1 /= np.linalg.norm(e1)
    return e1, np.cross(u, e1)


@dataclass(frozen=True)
class CameraCorrection(_Immutable):
    """The correction of X_WC from the shaft views so far (:func:`estimate_camera_correction`).

    Attributes:
        ok: all six directions observed; reason: why not ("" when ok).
        X_WC: the corrected camera pose (the directions the views do not observe held at the believed pose).
        xi: (6,) the correction D of C (rotation w rad about C's x, y, z; translation t m along them), about
            the centre c of the seen shaft stretches: the true camera sees the point the believed one predicts
            at p at D p = R(w) (p - c) + c + t.
        sigma: (6,) standard deviations of xi where observed (NaN where not).
        observed: (6,) bool per component of xi. n_observed: how many of the six independent directions the
            views observe (0-6). n_views: views used; n_rejected: views left out as outliers.
        residual_m: RMS distance of the corrected predicted axes from the measured ones at the ends of the seen
            stretches, m. max_view_residual_m: the largest such RMS of one view, m.
        centre_C: (3,) the centre c in the believed C, m. X_WC_believed: the pose corrected.
    """

    ok: bool = False
    reason: str = "no views"
    X_WC: RigidTransform = field(default_factory=RigidTransform)
    xi: tuple = (0.0,) * 6
    sigma: tuple = (math.nan,) * 6
    observed: tuple = (False,) * 6
    n_observed: int = 0
    n_views: int = 0
    n_rejected: int = 0
    residual_m: float = math.nan
    max_view_residual_m: float = math.nan
    centre_C: tuple = (math.nan,) * 3
    X_WC_believed: RigidTransform = field(default_factory=RigidTransform)

    def size(self, X_WC_believed: RigidTransform) -> tuple[float, float]:
        """(m, rad): how far the correction moves the centre of the seen stretches, and its rotation angle."""
        if self.n_views == 0:
            return 0.0, 0.0
        p_C = np.asarray(self.centre_C)
        move = float(np.linalg.norm(self.X_WC.multiply(p_C) - X_WC_believed.multiply(p_C)))
        angle = X_WC_believed.rotation().inverse().multiply(self.X_WC.rotation()).ToAngleAxis().angle()
        return move, float(angle)

    def to_dict(self, X_WC_believed: RigidTransform | None = None) -> dict:
        """The log's and the report's fields (mm, deg)."""
        out = dict(ok=self.ok, reason=self.reason, n_views=self.n_views, n_rejected=self.n_rejected,
                   n_observed=self.n_observed, observed=[a for a, o in zip(AXES, self.observed, strict=True) if o],
                   rotation_deg=[round(math.degrees(v), 5) for v in self.xi[:3]],
                   translation_mm=[round(v * 1e3, 4) for v in self.xi[3:]],
                   sigma=[None if math.isnan(s) else round(s * (180 / math.pi if i < 3 else 1e3), 5)
                          for i, s in enumerate(self.sigma)],
                   residual_mm=None if math.isnan(self.residual_m) else round(self.residual_m * 1e3, 4),
                   max_view_residual_mm=None if math.isnan(self.max_view_residual_m)
                   else round(self.max_view_residual_m * 1e3, 4))
        if X_WC_believed is not None:
            move, angle = self.size(X_WC_believed)
            out.update(move_at_tool_mm=round(move * 1e3, 4), angle_deg=round(math.degrees(angle), 5))
        return out


def _line_samples(views, config: CalibrationConfig) -> list:
    """Per view: [(x on the predicted axis at an end of the seen stretch, a point of the measured axis,
    a unit vector across it, sigma m)], two ends x two directions."""
    out = []
    for o in views:
        f = o.fit
        a_m, u_m = np.asarray(f.point_C), np.asarray(f.dir_C)
        a_p, u_p = np.asarray(o.pred_point_C), np.asarray(o.pred_dir_C)
        half = 0.5 * (f.span_m[1] - f.span_m[0])
        sig_t = float(np.max(f.sigma_tilt_rad)) if np.all(np.isfinite(f.sigma_tilt_rad)) else 0.0
        sig_c = float(np.max(f.sigma_offset_m)) if np.all(np.isfinite(f.sigma_offset_m)) else 0.0
        sigma = math.hypot(config.line_sigma_m, math.hypot(sig_c, half * sig_t))
        view = []
        for s in f.span_m:
            x = a_p + (float((a_m - a_p) @ u_p) + s) * u_p
            view += [(x, a_m, e, sigma) for e in _basis(u_m)]
        out.append(view)
    return out


def _solve(samples, c, config: CalibrationConfig):
    """MAP estimate about the centre c (3,): (xi (6,), posterior covariance (6, 6), data information (6, 6),
    per-equation residuals m, equations per view)."""
    rows, rhs, scale = [], [], []
    for x, a_m, e, sigma in samples:
        d = x - c
        skew = np.array([[0, -d[2], d[1]], [d[2], 0, -d[0]], [-d[1], d[0], 0]])
        rows.append(np.concatenate((-(e @ skew), e)) / sigma)
        rhs.append(-float(e @ (x - a_m)) / sigma)
        scale.append(sigma)
    A, b = np.asarray(rows), np.asarray(rhs)
    info = A.T @ A
    prior = np.diag([config.prior_sigma_rad ** -2] * 3 + [config.prior_sigma_m ** -2] * 3)
    cov = np.linalg.inv(info + prior)
    xi = cov @ (A.T @ b)
    return xi, cov, info, (A @ xi - b) * np.asarray(scale)


def estimate_camera_correction(observations, X_WC: RigidTransform, config: CalibrationConfig) -> CameraCorrection:
    """Joint estimate of the correction of X_WC from shaft views (lines), with a prior (see the module docstring).

    Each view asks that the predicted axis, moved by the small motion D (xi: rotation w about the centre of
    the seen stretches, translation t, in C), lie on the measured axis: two equations across the shaft at
    each end of the seen stretch, weighted by the fit's own uncertainty.

    Args:
        observations: registration.ToolObservations predicted with the believed pose ``X_WC`` (see
            registration.rebase; those without a fit are skipped).
        X_WC: the believed camera pose.
        config: CalibrationConfig (prior_sigma_m / _rad; observed_sigma_m / _rad: the observability thresholds;
            max_view_residual_m: the outlier bound).
    Returns:
        CameraCorrection: always the best estimate of the views (the believed pose without any); ``ok`` False,
        naming the unobserved directions, when the views cannot observe all six.
    """
    views = [o for o in observations if o is not None and o.ok]
    if not views:
        return CameraCorrection(X_WC=X_WC, reason="no view of the shaft", X_WC_believed=X_WC)
    per_view = _line_samples(views, config)
    keep = list(range(len(per_view)))
    rejected = 0
    while True:
        samples = [s for i in keep for s in per_view[i]]
        c = np.mean([x for x, *_ in samples], axis=0)
        xi, cov, info, res = _solve(samples, c, config)
        view_rms = np.sqrt(np.mean(res.reshape(len(keep), -1) ** 2, axis=1))
        worst = int(np.argmax(view_rms))
        if view_rms[worst] <= config.max_view_residual_m or len(keep) <= 2 or rejected >= len(per_view) // 3:
            break
        del keep[worst]
        rejected += 1
    # Observability from the data alone (the prior is not an observation): the directions whose standard
    # deviation is within the thresholds, rotation scaled so both thresholds are one.
    k = config.observed_sigma_m / config.observed_sigma_rad
    S = np.diag([1 / k] * 3 + [1.0] * 3)
    n_obs = int(np.count_nonzero(np.linalg.eigvalsh(S @ info @ S) > config.observed_sigma_m ** -2))
    sig = np.sqrt(np.maximum(np.diag(cov), 0.0))
    limits = np.array([config.observed_sigma_rad] * 3 + [config.observed_sigma_m] * 3)
    observed = sig <= limits * (1 + 1e-9)
    R_D = RotationMatrix(_rotvec_matrix(xi[:3]))
    D = RigidTransform(R_D, c + xi[3:] - R_D.matrix() @ c)
    ok = bool(np.all(observed))
    reason = "" if ok else (f"the views observe {n_obs} of 6 directions (not: "
                            f"{', '.join(a for a, o in zip(AXES, observed, strict=True) if not o)}); "
                            "views with the shaft in other directions are needed")
    return CameraCorrection(ok=ok, reason=reason, X_WC=X_WC.multiply(D.inverse()), xi=tuple(float(v) for v in xi),
                            sigma=tuple(float(v) if o else math.nan for v, o in zip(sig, observed, strict=True)),
                            observed=tuple(bool(o) for o in observed), n_observed=n_obs, n_views=len(keep),
                            n_rejected=rejected, residual_m=float(np.sqrt(np.mean(res ** 2))),
                            max_view_residual_m=float(view_rms.max()), centre_C=tuple(float(v) for v in c),
                            X_WC_believed=X_WC)


def _rotvec_matrix(w: np.ndarray) -> np.ndarray:
    """Rotation matrix (3, 3) of the rotation vector w (3,), rad."""
    th = float(np.linalg.norm(w))
    if th < 1e-15:
        return np.eye(3)
    k = np.asarray(w) / th
    K = np.array([[0, -k[2], k[1]], [k[2], 0, -k[0]], [-k[1], k[0], 0]])
    return np.eye(3) + math.sin(th) * K + (1 - math.cos(th)) * (K @ K)
