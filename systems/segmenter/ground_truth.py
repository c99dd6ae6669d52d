"""Simulation-only ground truth for perception: a geometric oracle segmenter.

``GeometricOracle(phantom, X_WP)`` labels a preprocessed cloud from the phantom's true geometry: a point
within (vessel radius + tolerance) of a vessel's centreline, and within 30 mm of the vessel's target
centre measured along the centreline, is a target point (1 duct, 2 artery); everything else is
background. It lets the procedure and its tests run without a trained network (scenario
``segmenter.use_ground_truth: true``) and isolates the robot side from segmentation errors.
"""

from __future__ import annotations

import time

import numpy as np

from lapclip.systems.geometry import TARGET_HALF_LENGTH_M, project_onto_polyline
from lapclip.systems.types import VESSEL_TARGET_LABEL, Cloud, Segmentation


class GeometricOracle:
    """Segmenter-like object (``segment_cloud(Cloud) -> Segmentation``) using the true geometry."""

    model_id = "oracle:geometry"

    def __init__(self, phantom, X_WP, tolerance_m: float = 1.0e-3):
        self._phantom = phantom
        self._X_PW = X_WP.inverse()
        self._tol = float(tolerance_m)

    def segment_cloud(self, cloud: Cloud) -> Segmentation:
        if not cloud.ok:
            return Segmentation(points=cloud.points, labels=np.zeros(len(cloud.points), np.uint8),
                                scores=np.zeros((len(cloud.points), 3), np.float32), X_WC=cloud.X_WC,
                                model_id=self.model_id, capture_id=cloud.capture_id,
                                reason=f"not segmented: {cloud.reason or 'empty cloud'}")
        t0 = time.perf_counter()
        points_C = np.asarray(cloud.points, float)
        points_P = self._X_PW.multiply(cloud.X_WC.multiply(points_C.T)).T
        labels = np.zeros(len(points_C), np.uint8)
        for name, vessel in self._phantom.vessels.items():
            s, dist = project_onto_polyline(points_P, vessel.centreline)
            s_target = self._phantom.target_arclength(name)
            on = (dist <= vessel.radius + self._tol) & (np.abs(s - s_target) <= TARGET_HALF_LENGTH_M)
            labels[on] = VESSEL_TARGET_LABEL[name]
        return Segmentation(points=np.asarray(points_C, np.float32), labels=labels,
                            scores=np.eye(3, dtype=np.float32)[labels], X_WC=cloud.X_WC,
                            model_id=self.model_id, elapsed_s=time.perf_counter() - t0,
                            capture_id=cloud.capture_id, reason="")
