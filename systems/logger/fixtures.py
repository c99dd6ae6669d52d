"""Hand-built port values (clouds, a fake segmenter and localizer, a plan) for the logger, viz and replay tests
and for trying the logger without the other stages."""

from __future__ import annotations

import numpy as np
from pydrake.math import RigidTransform, RollPitchYaw

from lapclip.systems.types import ClipTarget, Cloud, Localization, Plan, Segmentation, VesselStatus

X_WC = RigidTransform(RollPitchYaw(2.0, 0.1, 1.9), [1.50, 0.25, 0.95])


def make_cloud(capture_id: int = 0, n: int = 500, seed: int = 0, labelled: bool = True) -> Cloud:
    rng = np.random.default_rng(seed + capture_id)
    pts = (rng.normal(size=(n, 3)) * [0.05, 0.05, 0.02] + [0.0, 0.0, 1.3]).astype(np.float32)
    labels = fake_labels(pts) if labelled else None
    return Cloud(points=pts, X_WC=X_WC, time=0.1 * capture_id, labels=labels, capture_id=capture_id, reason="")


def fake_labels(points_C: np.ndarray) -> np.ndarray:
    """A deterministic 'segmenter': duct where x > 0.03, artery where x < -0.03, else background."""
    x = np.asarray(points_C)[:, 0]
    return np.where(x > 0.03, 1, np.where(x < -0.03, 2, 0)).astype(np.uint8)


def fake_segment(points_C: np.ndarray, capture_id: int = -1) -> Segmentation:
    labels = fake_labels(points_C)
    scores = np.eye(3, dtype=np.float32)[labels]
    return Segmentation(points=np.asarray(points_C, np.float32), labels=labels, scores=scores, X_WC=X_WC,
                        model_id="fake", elapsed_s=0.001, capture_id=capture_id, reason="")


def fake_localize(seg: Segmentation) -> Localization:
    """Targets at the world-frame centroid of each label, +-1 cm along W's x axis; 'splines' are arrays."""
    targets, splines, status = [], {}, {}
    for vessel, label in (("cystic_duct", 1), ("cystic_artery", 2)):
        mask = seg.labels == label
        found = int(mask.sum()) >= 15
        if found:
            c = (seg.X_WC @ seg.points[mask].astype(float).T).T.mean(axis=0)
            splines[vessel] = c + np.linspace(-0.02, 0.02, 10)[:, None] * [1.0, 0.0, 0.0]
        else:
            splines[vessel] = None
        status[vessel] = VesselStatus(vessel, found, int(mask.sum()), 0.0, "" if found else "too few points")
        for i, f in enumerate((0.35, 0.5, 0.65)):
            if found:
                p = c + [0.01 * (i - 1), 0.0, 0.0]
                targets.append(ClipTarget(vessel, i, f, p_W=p, tangent_W=np.array([1.0, 0, 0]),
                                          X_WT=RigidTransform(RollPitchYaw(np.pi, 0, 0), p), found=True))
            else:
                targets.append(ClipTarget(vessel, i, f))
    return Localization(splines_W=splines, splines_C={}, targets=targets, status=status,
                        capture_id=seg.capture_id)


def make_plan(plan_id: str = "plan-0", ok: bool = True) -> Plan:
    t = np.linspace(0, 2.0, 21)
    p = np.stack([0.6 + 0.0 * t, 0.0 * t, 0.24 - 0.1 * t], axis=1)
    return Plan(plan_id=plan_id, vessel="cystic_duct", index=0, X_WT_target=RigidTransform(p[-1]), t_s=t,
                q=np.zeros((21, 7)), p_WT=p, R_WT=np.tile(np.eye(3), (21, 1, 1)),
                phase=np.array(["approach"] * 21), t_insert_end_s=2.0, duration_s=2.0, ok=ok,
                reason="" if ok else "joint limit", verification={"rcm_max_error_m": 1e-4})
