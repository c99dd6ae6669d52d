"""Ordered cubic B-spline fits of vessel skeletons, evaluated by arc length.

Ordering: the skeleton nodes come ordered along the curve (:mod:`skeleton`: MST diameter path, or
the region's principal axis); :func:`orient_nodes` fixes the direction with a scene convention, a unit
vector along the vessels' course (from the gallbladder neck towards the common bile duct, given by the
scenario), never a camera axis.

Fitting: :func:`fit_vessel_spline` uses scipy's ``splprep`` (FITPACK), cubic, chord-length parameter,
unit weights, with the smoothing bound ``s_total = n_nodes * smoothing_per_point_m2`` (m^2), i.e. an RMS
bound of ``sqrt(smoothing_per_point_m2)`` per node whatever the node count. The paper's absolute
``s = 5e-4`` (m^2 on its metre test set, for its 15 skeleton nodes) is 3.3e-5 m^2 per node (5.8 mm RMS,
nearly a cubic polynomial), its prediction setting 2e-5 is 1.3e-6 m^2 per node (1.15 mm RMS). Our nodes
are bin means at 3 mm spacing, so we default to 1e-7 m^2 (0.32 mm RMS).
"""

from __future__ import annotations

import logging
import warnings

import numpy as np
from pydrake.math import RigidTransform
from scipy.interpolate import BSpline, splprep
from scipy.spatial import cKDTree

from lapclip.systems.geometry import polyline_length

log = logging.getLogger(__name__)

_GAUSS5 = np.polynomial.legendre.leggauss(5)


class VesselSpline:
    """A cubic B-spline curve with an arc-length table, in one frame.

    The parameter runs over [u0, u1]; the direction is the vessel's (gallbladder neck onwards) when
    built through :func:`fit_vessel_spline`. Arc lengths s are metres from the start, 0 <= s <= length.

    Attributes:
        bspline: scipy BSpline with (n_coef, 3) coefficients, metres.
        frame: name of the frame the curve is expressed in ("W", "C", ...).
        residual_m: RMS distance of the fitted nodes to the curve (NaN when unknown).
        n_nodes: number of nodes it was fitted to.
    """

    _TABLE = 512

    def __init__(self, bspline: BSpline, frame: str = "W", residual_m: float = float("nan"),
                 n_nodes: int = 0):
        self.bspline = bspline
        self.frame = frame
        self.residual_m = float(residual_m)
        self.n_nodes = int(n_nodes)
        k = bspline.k
        self.u0, self.u1 = float(bspline.t[k]), float(bspline.t[-k - 1])
        self._d1 = bspline.derivative(1)
        self._d2 = bspline.derivative(2) if k >= 2 else None
        # Arc-length table: Gauss-Legendre (5 nodes) per table interval of the speed |C'(u)|.
        u = np.linspace(self.u0, self.u1, self._TABLE + 1)
        g, gw = _GAUSS5
        h = np.diff(u)
        uq = (u[:-1, None] + 0.5 * h[:, None] * (g[None, :] + 1.0)).ravel()
        speed = np.linalg.norm(self._d1(uq), axis=1).reshape(len(h), 5)
        ds = 0.5 * h * (speed @ gw)
        self._u_tab = u
        self._s_tab = np.concatenate([[0.0], np.cumsum(ds)])
        self._p_tab = bspline(u)
        self._tree = None  # KD-tree of the table points, built on the first closest-point query

    # -- basic properties ------------------------------------------------------------------------
    @property
    def length(self) -> float:
        """Arc length, metres."""
        return float(self._s_tab[-1])

    def u_at(self, s) -> np.ndarray:
        """Parameter at arc length(s) s (clamped to [0, length])."""
        return np.interp(np.clip(s, 0.0, self.length), self._s_tab, self._u_tab)

    def s_at(self, u) -> np.ndarray:
        """Arc length at parameter(s) u."""
        return np.interp(u, self._u_tab, self._s_tab)

    def point(self, s) -> np.ndarray:
        """Point(s) at arc length s: (3,) for a scalar, (K, 3) for (K,)."""
        return self.bspline(self.u_at(s))

    def tangent(self, s) -> np.ndarray:
        """Unit tangent(s) at arc length s, along the curve's direction: (3,) or (K, 3)."""
        d = self._d1(self.u_at(s))
        return d / np.linalg.norm(d, axis=-1, keepdims=True)

    def sample(self, n: int) -> np.ndarray:
        """(n, 3) points evenly spaced in arc length from start to end."""
        return self.point(np.linspace(0.0, self.length, n))

    # -- distances -------------------------------------------------------------------------------
    def closest(self, points: np.ndarray, newton_steps: int = 6) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Closest points on the curve (not on samples) for query points.

        A dense initial guess (the nearest of the 513 arc-length table samples) is refined by Newton steps on
        f(u) = (C(u) - p) . C'(u), clamped to the parameter interval.

        Args:
            points: (K, 3) or (3,) query points, same frame.
        Returns:
            (s (K,) arc lengths, foot points (K, 3), distances (K,)), metres.
        """
        P = np.atleast_2d(np.asarray(points, dtype=np.float64))
        ug = self._u_tab
        if self._tree is None:
            self._tree = cKDTree(self._p_tab)
        _, idx = self._tree.query(P)
        u = ug[idx]
        du_max = ug[1] - ug[0]
        for _ in range(newton_steps):
            c, d1 = self.bspline(u), self._d1(u)
            r = c - P
            f = np.sum(r * d1, axis=1)
            fp = np.sum(d1 * d1, axis=1)
            if self._d2 is not None:
                fp = fp + np.sum(r * self._d2(u), axis=1)
            step = np.where(fp > 0, -f / np.where(fp > 0, fp, 1.0), 0.0)
            u = np.clip(u + np.clip(step, -du_max, du_max), self.u0, self.u1)
        foot = self.bspline(u)
        return self.s_at(u), foot, np.linalg.norm(foot - P, axis=1)

    def closest_point(self, p: np.ndarray) -> tuple[float, np.ndarray, float]:
        """Closest point on the curve to one point p (3,): (s, foot (3,), distance)."""
        s, foot, d = self.closest(np.asarray(p, float).reshape(1, 3))
        return float(s[0]), foot[0], float(d[0])

    def distance(self, points: np.ndarray) -> np.ndarray:
        """(K,) distances of points (K, 3) to the curve, metres."""
        return self.closest(points)[2]

    # -- frames and direction ------------------------------------------------------------------
    def transformed(self, X_AB: RigidTransform, frame: str = "") -> VesselSpline:
        """This curve (expressed in B) expressed in A: B-splines are affine invariant, so the
        coefficients are transformed; arc lengths are unchanged."""
        R = X_AB.rotation().matrix()
        p = X_AB.translation()
        c = np.asarray(self.bspline.c) @ R.T + p[None, :]
        return VesselSpline(BSpline(self.bspline.t, c, self.bspline.k), frame or "?", self.residual_m,
                            self.n_nodes)

    def reversed(self) -> VesselSpline:
        """The same curve traversed the other way."""
        t = self.bspline.t
        b = BSpline(t[0] + t[-1] - t[::-1], np.asarray(self.bspline.c)[::-1].copy(), self.bspline.k)
        return VesselSpline(b, self.frame, self.residual_m, self.n_nodes)

    def __repr__(self) -> str:
        return (f"VesselSpline(frame={self.frame!r}, length={self.length * 1e3:.1f} mm, "
                f"n_nodes={self.n_nodes}, residual={self.residual_m * 1e3:.2f} mm)")


def orient_nodes(nodes: np.ndarray, course: np.ndarray) -> np.ndarray:
    """Ordered nodes (M, 3), reversed if needed so that end - start has a non-negative component
    along ``course`` (unit vector in the nodes' frame: gallbladder neck towards the common bile duct)."""
    if len(nodes) >= 2 and float(np.dot(nodes[-1] - nodes[0], course)) < 0.0:
        return nodes[::-1].copy()
    return nodes


def fit_vessel_spline(nodes: np.ndarray, smoothing_per_point_m2: float, frame: str = "W",
                      course: np.ndarray | None = None) -> VesselSpline:
    """Cubic smoothing B-spline through ordered nodes (module docstring).

    Args:
        nodes: (M, 3) ordered skeleton nodes, M >= 2, metres.
        smoothing_per_point_m2: s per node, m^2 (s_total = M * this).
        frame: frame name of the nodes.
        course: optional unit vector in that frame; the nodes are oriented along it first.
    Returns:
        The spline (degree min(3, M - 1)) with its RMS node residual.
    Raises:
        ValueError for fewer than 2 distinct nodes.
    """
    X = np.asarray(nodes, dtype=np.float64)
    keep = np.concatenate([[True], np.linalg.norm(np.diff(X, axis=0), axis=1) > 1e-9])
    X = X[keep]
    if len(X) < 2:
        raise ValueError("fewer than 2 distinct skeleton nodes")
    if course is not None:
        X = orient_nodes(X, np.asarray(course, float))
    k = min(3, len(X) - 1)
    poly_len = polyline_length(X)
    s_total = len(X) * max(smoothing_per_point_m2, 0.0)
    for attempt in range(6):
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")
            (t, c, k), u = splprep(X.T, s=s_total, k=k)
        b = BSpline(np.asarray(t), np.asarray(c).T, k)
        spline = VesselSpline(b, frame, float(np.sqrt(np.mean(np.sum((b(u) - X) ** 2, axis=1)))), len(X))
        # FITPACK guard: with few, noisy nodes and a small s, splprep can return a curve that loops
        # far between nodes. Such a curve is much longer than the node polyline; smooth more.
        if spline.length <= 1.1 * poly_len + 1e-4:
            break
        log.debug("splprep overshoot (%.1f mm vs %.1f mm); smoothing x4", spline.length * 1e3, poly_len * 1e3)
        s_total = max(4.0 * s_total, len(X) * 1e-8)
    return spline
