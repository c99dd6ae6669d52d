"""Clearance of the clip applier's shaft from the phantom's meshes: the simulator's truth.

Plans are verified against the capture they were made from (systems/rcm/cloud_clearance.py); in simulation
this figure is recorded beside that one as its check, and decides only with ``planner.clearance: truth``
(docs/architecture.md, "Plan clearance from the capture").

``ShaftClearance(phantom, X_WP)(q)`` returns the smallest distance (m) between the shaft's surface and
the phantom's mesh vertices (liver, gallbladder, fat, vessels, bench items), for joint positions q.
The shaft is the segment from the jaws' base back 0.33 m along the shaft axis, radius 5 mm; the jaws
themselves are excluded (they are meant to straddle the vessel). Distances are to mesh *vertices*, so
they overestimate the true clearance by at most half a mesh edge (the phantom builder's edges are a few
mm); set PlannerConfig.min_clearance_m with that in mind.
"""

from __future__ import annotations

import numpy as np
from scipy.spatial import cKDTree

from lapclip.models.robot import MakePandaPlant

SHAFT_LENGTH_M = 0.33
SHAFT_RADIUS_M = 0.005
SAMPLE_SPACING_M = 0.004


class ShaftClearance:
    """Callable q -> min clearance (m) of the shaft from the phantom (see the module docstring)."""

    def __init__(self, phantom, X_WP, plant=None):
        vertices = [np.asarray(m.vertices, float) for _, m in phantom.meshes_flat()]
        points_P = np.vstack(vertices) if vertices else np.zeros((0, 3))
        self._points_W = (X_WP.GetAsMatrix4() @ np.c_[points_P, np.ones(len(points_P))].T).T[:, :3]
        self._tree = cKDTree(self._points_W) if len(points_P) else None
        if plant is None:
            plant, _, _ = MakePandaPlant()
        self._plant = plant
        self._context = plant.CreateDefaultContext()
        self._S = plant.GetFrameByName("clip_shaft")
        n = int(round(SHAFT_LENGTH_M / SAMPLE_SPACING_M)) + 1
        # Sample points along the shaft in S (S z along the shaft, pointing out of the tool's end).
        self._p_S = np.c_[np.zeros(n), np.zeros(n), -np.linspace(0.0, SHAFT_LENGTH_M, n)]

    def shaft_points_W(self, q: np.ndarray) -> np.ndarray:
        self._plant.SetPositions(self._context, np.asarray(q, float))
        X_WS = self._plant.CalcRelativeTransform(self._context, self._plant.world_frame(), self._S)
        return X_WS.multiply(self._p_S.T).T

    def __call__(self, q: np.ndarray) -> float:
        if self._tree is None:
            return float("inf")
        d, _ = self._tree.query(self.shaft_points_W(q))
        return float(np.min(d) - SHAFT_RADIUS_M)
