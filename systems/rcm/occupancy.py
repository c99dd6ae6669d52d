"""Occupancy from one capture and the clearance of the clip applier's shaft from it (pure functions).

The camera sees the front of everything the shaft could meet; a plan is verified against that, the same
on the simulated bench and on the arm (docs/architecture.md, "Plan clearance from the capture"). The
occupancy of a capture is:

- every preprocessed point of the capture (frame C, moved to W with the capture's X_WC), except
- the tool's own points: within ``tool_radius_m`` of the tool's axis at the joint positions of the capture,
- the target vessel inside the open jaws: within ``vessel_radius_m`` of the line through T along T's y axis
  (the vessel's course at a clip pose) and within ``jaw_reach_m`` of T along that line,
- plus, for each point kept, the space behind it along its camera ray for ``behind_m`` (sampled every
  ``behind_step_m``): the camera sees only the front of the tissue.

The shaft is the segment from the jaws' base (JAW_BASE_M behind T) back SHAFT_LENGTH_M along T's z axis,
radius SHAFT_RADIUS_M (the jaws are excluded: they are meant to straddle the vessel), sampled every
``sample_spacing_m``; samples closer than ``trocar_clear_m`` to the trocar point, or outside the body (in
front of the trocar), are not checked. A clearance is the distance from a sample to the nearest occupied
point, less the shaft radius and ``noise_margin_m``; the query is a KD-tree over the occupied points,
vectorized over every sample of every pose, searching no further than ``max_distance_m``.

Units: m. Shapes are given per function.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from scipy.spatial import cKDTree

from lapclip.systems.rcm.config import CloudClearanceConfig

SHAFT_LENGTH_M = 0.33
SHAFT_RADIUS_M = 0.005
# The jaws' base (the clip_shaft frame S) lies this far behind T along T's z axis; the jaws end as far ahead.
JAW_BASE_M = 0.0115
# The query's first pass: every COARSE-th shaft sample, searching COARSE_SEARCH_M around it.
COARSE = 4
COARSE_SEARCH_M = 0.02


def points_in_world(points_C: np.ndarray, X_WC) -> tuple[np.ndarray, np.ndarray]:
    """(points (N, 3) in W, camera origin p_WC (3,)) of a capture's points (N, 3) in C (m)."""
    M = X_WC.GetAsMatrix4()
    P = np.asarray(points_C, float).reshape(-1, 3)
    return P @ M[:3, :3].T + M[:3, 3], M[:3, 3].copy()


def near_segment(points: np.ndarray, a: np.ndarray, b: np.ndarray, radius: float) -> np.ndarray:
    """(N,) bool: points (N, 3) within ``radius`` of the segment a-b (3,) each (one frame, m)."""
    d = np.asarray(b, float) - a
    L2 = float(d @ d)
    s = np.clip((points - a) @ d / L2, 0.0, 1.0) if L2 > 0 else np.zeros(len(points))
    return np.linalg.norm(points - (a + s[:, None] * d), axis=1) <= radius


def in_jaws(points_W: np.ndarray, X_WT, vessel_radius_m: float, jaw_reach_m: float) -> np.ndarray:
    """(N,) bool: points (N, 3) in W that belong to the vessel between the open jaws at the clip pose X_WT
    (within ``vessel_radius_m`` of the line through T along T's y axis, within ``jaw_reach_m`` of T along it)."""
    M = X_WT.GetAsMatrix4()
    p_T = (points_W - M[:3, 3]) @ M[:3, :3]   # the points in T
    return (np.hypot(p_T[:, 0], p_T[:, 2]) <= vessel_radius_m) & (np.abs(p_T[:, 1]) <= jaw_reach_m)


def behind(points_W: np.ndarray, p_WC: np.ndarray, depth_m: float, step_m: float) -> np.ndarray:
    """(N (m + 1), 3): the points (N, 3, W) and copies of them moved away from the camera at p_WC (3,)
    along their rays by step_m, 2 step_m, ... up to depth_m (m = floor(depth_m / step_m))."""
    if len(points_W) == 0 or depth_m <= 0.0:
        return np.asarray(points_W, float).reshape(-1, 3)
    u = points_W - p_WC
    u /= np.maximum(np.linalg.norm(u, axis=1, keepdims=True), 1e-12)
    steps = np.arange(int(np.floor(depth_m / step_m + 1e-9)) + 1) * step_m
    return (points_W[None, :, :] + steps[:, None, None] * u[None, :, :]).reshape(-1, 3)


def shaft_samples(R_WT: np.ndarray, p_WT: np.ndarray, p_WR: np.ndarray, config: CloudClearanceConfig):
    """Query samples on the shaft axis of K tip poses.

    Args:
        R_WT: (K, 3, 3) tip rotations in W. p_WT: (K, 3) tip positions in W, m.
        p_WR: (3,) the trocar point in W, m.
    Returns:
        (points (K, n, 3) in W, checked (K, n) bool, s (n,) distance of each sample behind T along the shaft, m).
    """
    n = int(round(SHAFT_LENGTH_M / config.sample_spacing_m)) + 1
    s = JAW_BASE_M + np.linspace(0.0, SHAFT_LENGTH_M, n)
    z = np.asarray(R_WT, float)[:, :, 2]                                   # (K, 3) shaft direction
    pts = np.asarray(p_WT, float)[:, None, :] - s[None, :, None] * z[:, None, :]
    depth = np.einsum("kni,ki->kn", pts - np.asarray(p_WR, float), z)     # beyond the trocar, along the shaft
    return pts, depth >= config.trocar_clear_m, s


@dataclass(frozen=True)
class ShaftClearanceAt:
    """The smallest clearance of the shaft over a set of poses and where it occurs.

    Attributes:
        clearance_m: shaft surface to the nearest occupied point, less the noise margin, m (at most
            max_distance_m less radius and margin; +inf when nothing was checked).
        k: index of the pose (among those queried) where it occurs (-1: none).
        p_W: (3,) the shaft axis point there, W, m. obstacle_W: (3,) the occupied point nearest to it.
        behind_tip_m: how far behind the tip (T) along the shaft that point is, m.
    """

    clearance_m: float
    k: int = -1
    p_W: np.ndarray | None = None
    obstacle_W: np.ndarray | None = None
    behind_tip_m: float = float("nan")


class Occupancy:
    """The occupied points of one capture (W, m) in a KD-tree, and shaft clearance queries against them.

    Args:
        points_W: (M, 3) occupied points in W (see :func:`occupancy_points`).
        p_WR: (3,) trocar point in W.
        config: CloudClearanceConfig.
    """

    def __init__(self, points_W: np.ndarray, p_WR: np.ndarray, config: CloudClearanceConfig):
        self.points_W = np.asarray(points_W, float).reshape(-1, 3)
        self.p_WR = np.asarray(p_WR, float)
        self.config = config
        self._tree = cKDTree(self.points_W) if len(self.points_W) else None

    def shaft_clearance(self, R_WT: np.ndarray, p_WT: np.ndarray) -> ShaftClearanceAt:
        """Smallest clearance over K tip poses, R_WT (K, 3, 3) and p_WT (K, 3) in W (m).

        Exact over the samples, in two passes: every COARSE-th sample within a short search radius (all of
        max_distance_m when nothing is that near), then only the samples whose lower bound (their coarse
        neighbour's distance less the spacing between them) could beat the best coarse distance."""
        c = self.config
        pts, checked, s = shaft_samples(R_WT, p_WT, self.p_WR, c)
        if self._tree is None or not np.any(checked):
            return ShaftClearanceAt(float("inf"))
        K, n = checked.shape
        j_c = np.arange(0, n, COARSE)
        radius = min(COARSE_SEARCH_M, c.max_distance_m)
        d_c = np.full((K, len(j_c)), np.inf)
        sel = checked[:, j_c]
        d_c[sel] = self._tree.query(pts[:, j_c][sel], distance_upper_bound=radius)[0]
        if not np.isfinite(d_c).any() and radius < c.max_distance_m:   # far from everything: search wider
            radius = c.max_distance_m
            d_c[sel] = self._tree.query(pts[:, j_c][sel], distance_upper_bound=radius)[0]
        best = float(min(np.min(d_c), c.max_distance_m))
        # Lower bound of every sample from its nearest coarse sample (unchecked coarse samples bound nothing).
        nearest = np.minimum(np.rint(np.arange(n) / COARSE).astype(int), len(j_c) - 1)
        gap = np.abs(np.arange(n) - j_c[nearest]) * c.sample_spacing_m
        lower = np.where(sel[:, nearest], np.minimum(d_c[:, nearest], radius), -np.inf) - gap
        kk, jj = np.nonzero(checked & (lower <= best))
        d, i = self._tree.query(pts[kk, jj], distance_upper_bound=best + 1e-9)
        if len(d) == 0 or not np.isfinite(np.min(d)):   # nothing within max_distance_m of the shaft
            return ShaftClearanceAt(best - SHAFT_RADIUS_M - c.noise_margin_m)
        m = int(np.argmin(d))
        return ShaftClearanceAt(float(d[m]) - SHAFT_RADIUS_M - c.noise_margin_m, int(kk[m]), pts[kk[m], jj[m]].copy(),
                                self.points_W[i[m]].copy(), float(s[jj[m]]))


def occupancy_points(points_C: np.ndarray, X_WC, X_WT_clip, tool_axis_W: tuple[np.ndarray, np.ndarray] | None,
                     config: CloudClearanceConfig) -> np.ndarray:
    """The occupied points (M, 3) in W of a capture (see the module docstring).

    Args:
        points_C: (N, 3) the capture's preprocessed points in C, m. X_WC: its camera pose.
        X_WT_clip: the clip pose whose jaws hold the target vessel (RigidTransform), or None.
        tool_axis_W: (a, b) the tool's axis at the capture, (3,) each in W (jaws' end, back end), or None.
        config: CloudClearanceConfig.
    """
    P, p_WC = points_in_world(points_C, X_WC)
    keep = np.ones(len(P), bool)
    if tool_axis_W is not None:
        keep &= ~near_segment(P, tool_axis_W[0], tool_axis_W[1], config.tool_radius_m)
    if X_WT_clip is not None:
        keep &= ~in_jaws(P, X_WT_clip, config.vessel_radius_m, config.jaw_reach_m)
    return behind(P[keep], p_WC, config.behind_m, config.behind_step_m)
