"""The paper's spline metrics (docs/architecture.md "Metrics"), done right, plus the reference's variant.

* :func:`chamfer_to_curve`: asymmetric chamfer from 200 points evenly spaced *in arc length* along the
  reference spline, 10 % trimmed at each end (the middle 160), to the predicted *curve* (closest points
  by Newton refinement, not nearest samples); metres.
* :func:`chamfer_nearest_sample`: the reference code's variant, distance to the nearest of 200 samples
  of the predicted spline (biased upward by up to half the sample spacing); for comparison.
* :func:`chamfer_centreline`: the same chamfer from the sample's true centreline, restricted to the
  target region (the 60 mm centred, along the vessel, on the stored target centre), optionally to
  the part of it where the ground-truth region has points (occlusions can hide a region's end).
* Success: chamfer < 0.75 mm (SUCCESS_THRESHOLD_M); a missing spline fails.
* :func:`localize_and_score`: per-target figures of one cloud for ``lapclip evaluate``.
"""

from __future__ import annotations

import numpy as np
from pydrake.math import RigidTransform

from lapclip.systems.geometry import TARGET_HALF_LENGTH_M, arc_lengths, project_onto_polyline, resample_polyline
from lapclip.systems.localizer.config import LocalizerConfig
from lapclip.systems.localizer.localize import localize_vessel
from lapclip.systems.types import VESSEL_TARGET_LABEL, VESSELS

SUCCESS_THRESHOLD_M = 0.00075
N_REFERENCE = 200
TRIM = 0.1


def _trimmed_reference(n: int, trim: float) -> slice:
    return slice(int(n * trim), int(n * (1.0 - trim)))


def chamfer_to_curve(reference, predicted, n: int = N_REFERENCE, trim: float = TRIM) -> float:
    """Mean distance from the trimmed reference samples to the predicted curve, metres (NaN if missing).

    Args:
        reference, predicted: VesselSpline (same frame) or None.
    """
    if reference is None or predicted is None:
        return float("nan")
    ref = reference.sample(n)[_trimmed_reference(n, trim)]
    return float(np.mean(predicted.distance(ref)))


def chamfer_nearest_sample(reference, predicted, n: int = N_REFERENCE, n_pred: int = N_REFERENCE,
                           trim: float = TRIM) -> float:
    """The reference code's variant: distance to the nearest of ``n_pred`` predicted samples, metres."""
    if reference is None or predicted is None:
        return float("nan")
    ref = reference.sample(n)[_trimmed_reference(n, trim)]
    pred = predicted.sample(n_pred)
    d2 = np.sum((ref[:, None, :] - pred[None, :, :]) ** 2, axis=2)
    return float(np.mean(np.sqrt(d2.min(axis=1))))


def centreline_region(centreline: np.ndarray, centre: np.ndarray | None,
                      half_length: float = TARGET_HALF_LENGTH_M, n: int = N_REFERENCE,
                      visible_points: np.ndarray | None = None) -> np.ndarray:
    """(n, 3) reference samples along the part of a centreline polyline within ``half_length`` (along
    the vessel) of the target centre (its closest point on the polyline; the middle by arc length when
    ``centre`` is None). With ``visible_points`` (K, 3) (the ground-truth labelled region), the part is
    further limited to the arc-length span of their closest points on the centreline (where the vessel
    is seen at all). Closest points are the nearest of ``max(2000, M)`` samples evenly spaced along the
    polyline (M: its vertex count)."""
    P = np.asarray(centreline, float)
    samples = max(2000, len(P))
    if centre is None or not np.all(np.isfinite(centre)):
        s_c = 0.5 * arc_lengths(P)[-1]
    else:
        s_c = float(project_onto_polyline(np.asarray(centre, float), P, samples=samples)[0][0])
    s0, s1 = s_c - half_length, s_c + half_length
    if visible_points is not None and len(visible_points):
        s_vis, _ = project_onto_polyline(np.asarray(visible_points, float), P, samples=samples)
        s0, s1 = max(s0, float(s_vis.min())), min(s1, float(s_vis.max()))
    return resample_polyline(P, n, start=s0, stop=s1)


def chamfer_centreline(centreline: np.ndarray, centre, predicted, trim: float = TRIM,
                       half_length: float = TARGET_HALF_LENGTH_M, visible_points: np.ndarray | None = None) -> float:
    """Chamfer from the true centreline's target region (trimmed) to a predicted centreline spline, m.
    ``visible_points``: limit the region to where the ground-truth region has points (centreline_region)."""
    if predicted is None or centreline is None or len(centreline) < 2:
        return float("nan")
    ref = centreline_region(centreline, centre, half_length, visible_points=visible_points)
    return float(np.mean(predicted.distance(ref[_trimmed_reference(N_REFERENCE, trim)])))


def success(chamfer_m: float) -> bool:
    """Chamfer below 0.75 mm; NaN (missing spline) fails."""
    return bool(np.isfinite(chamfer_m) and chamfer_m < SUCCESS_THRESHOLD_M)


def spline_found_rate(per_target: list[dict]) -> float:
    """Fraction of target regions with a fitted spline (entries of localize_and_score)."""
    return float(np.mean([bool(r["found"]) for r in per_target])) if per_target else float("nan")


def _as_transform(X) -> RigidTransform:
    if isinstance(X, RigidTransform):
        return X
    return RigidTransform(np.asarray(X, float).reshape(4, 4))


def localize_and_score(points_C: np.ndarray, pred_labels: np.ndarray, sample: dict,
                       config: LocalizerConfig | None = None, *, radius_from_sample: bool = False) -> list[dict]:
    """Localize both vessels from predicted labels and score them against the sample's references.

    Args:
        points_C: (N, 3) points in C, metres (the cloud that was segmented).
        pred_labels: (N,) predicted labels (1 = target duct, 2 = target artery; others ignored).
        sample: the data engineer's sample dict (keys: points, labels, X_WC, centreline_<vessel>,
            target_centre_<vessel>, radius_<vessel>, ...); labels are ground truth (7 or 3 classes).
        config: localizer settings.
        radius_from_sample: use the sample's vessel radius for the surface correction (a known-radius
            oracle) instead of ``config.vessel_radius_m``.
    Returns:
        Per vessel (duct first): {vessel, label, found, n_points, reference_found, chamfer_mm,
        chamfer_nearest_sample_mm, success, chamfer_centreline_mm, success_centreline,
        chamfer_centreline_visible_mm, success_centreline_visible}. ``chamfer_mm`` compares the surface
        splines (prediction vs the ground-truth region through the same fitting, as the paper);
        ``chamfer_centreline_mm`` the corrected spline with the true centreline over the whole 60 mm
        target region, ``..._visible_mm`` over the part of it where the ground-truth region has points.
        Distances in mm (report fields); NaN when a spline is missing.
    """
    config = config or LocalizerConfig()
    X_WC = _as_transform(sample.get("X_WC", np.eye(4)))
    pts = np.asarray(points_C, float).reshape(-1, 3)
    pred = np.asarray(pred_labels).ravel()
    ref_pts = np.asarray(sample["points"], float).reshape(-1, 3)
    ref_lab = np.asarray(sample["labels"]).ravel()
    out = []
    for vessel in VESSELS:
        label = VESSEL_TARGET_LABEL[vessel]
        radius = sample.get(f"radius_{vessel}") if radius_from_sample else None
        radius = None if radius is None else float(radius)
        p = localize_vessel(pts[pred == label], X_WC, vessel, config, radius)
        r = localize_vessel(ref_pts[ref_lab == label], X_WC, vessel, config, radius)
        ch = chamfer_to_curve(r.surface_spline_C, p.surface_spline_C)
        chn = chamfer_nearest_sample(r.surface_spline_C, p.surface_spline_C)
        cl = sample.get(f"centreline_{vessel}")
        centre = sample.get(f"target_centre_{vessel}")
        cl = None if cl is None else np.asarray(cl, float)
        centre = None if centre is None else np.asarray(centre, float)
        chc = chamfer_centreline(cl, centre, p.spline_C)
        chv = chamfer_centreline(cl, centre, p.spline_C, visible_points=ref_pts[ref_lab == label])
        out.append({"vessel": vessel, "label": label, "found": p.status.found, "n_points": p.status.n_points,
                    "reason": p.status.reason, "reference_found": r.status.found,
                    "chamfer_mm": ch * 1e3, "chamfer_nearest_sample_mm": chn * 1e3, "success": success(ch),
                    "chamfer_centreline_mm": chc * 1e3, "success_centreline": success(chc),
                    "chamfer_centreline_visible_mm": chv * 1e3, "success_centreline_visible": success(chv)})
    return out
