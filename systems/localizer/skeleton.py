"""Curve skeletons of small target regions by Laplacian-based contraction (Cao et al. 2010).

The regions are 15 to a few hundred points of a vessel's visible surface, voxelised at about 3 mm.
The pipeline is deterministic (no random starts anywhere):

1. :func:`clean_points` drops non-finite and duplicated points.
2. :func:`contract_points` contracts the cloud onto a thin curve. The point-cloud Laplacian is the
   row-normalised *uniform* Laplacian ``L = I - D^-1 A`` of the symmetrised kNN graph of the region
   (cotangent-free, as a point cloud has no mesh; row-normalised, so ``L @ P`` is the offset of each
   point from the mean of its neighbours, in metres, and every weight below is dimensionless and the
   result scale-free). Each iteration solves the weighted least squares
   ``[W_L L; W_H] P' = [0; W_H P]`` through its normal equations (sparse LU; a dense Cholesky below
   400 points, where it is faster) with Cao et al.'s schedule:
   ``W_L <- s_L W_L`` per iteration and ``W_H,i = sqrt(A_i^0 / A_i^t)`` (clipped to [1, max]), where the local area
   ``A_i = sqrt(l1 l2)`` comes from the two largest eigenvalues of the covariance of point i's kNN
   neighbourhood (fixed connectivity, current positions). It stops when the mean local thickness
   ``sqrt(l0 + l1)`` has fallen to ``thickness_ratio_stop`` of its start (the point-cloud analogue of
   Cao's volume ratio) or after ``max_iterations``.
3. ``order_along_curve`` (lapclip.systems.geometry) orders the contracted points: the diameter path of
   their Euclidean minimum spanning tree, lightly smoothed, is the curve; every point gets the arc length
   of its projection onto it.
4. ``bin_nodes`` (lapclip.systems.geometry) samples skeleton nodes by binning the arc length
   (``node_spacing_m``); a node is the mean of the contracted points in its bin (deterministic, unlike a
   random-start FPS). The nodes lie on the centroid of the *visible* cross-section (the upper surface of
   a vessel), not on its centreline; :mod:`localize` corrects that. Contraction shortens a region at its
   ends (most where the points are sparse); ``extend_ends`` (lapclip.systems.geometry) prolongs the chain
   to the farthest points.

Fallback: when the contraction degenerates (a failed solve, non-finite values, or a diameter path
shorter than half the region's principal extent), the arc length is the projection of the points
on the region's principal axis (PCA), and the same binning gives the nodes. The result says which
method was used.
"""

from __future__ import annotations

import logging
from dataclasses import dataclass

import numpy as np
import scipy.sparse as sp
from scipy.linalg import cho_factor, cho_solve
from scipy.sparse.linalg import splu
from scipy.spatial import cKDTree

from lapclip.systems.geometry import bin_nodes, extend_ends, gap_components, order_along_curve
from lapclip.systems.localizer.config import SkeletonConfig

log = logging.getLogger(__name__)

# Up to this many points the normal equations are solved densely (Cholesky), above with sparse LU.
_DENSE_MAX = 400


@dataclass
class Skeleton:
    """Skeleton of one region.

    Attributes:
        nodes: (M, 3) float64 skeleton nodes ordered along the curve (direction arbitrary), metres, in
            the frame of the input points; empty when ``reason`` is set.
        points: (N, 3) the cleaned points used (frame of the input).
        arc_s: (N,) arc-length coordinate of each cleaned point along the skeleton, metres.
        contracted: (N, 3) contracted points (equal to ``points`` for the PCA fallback).
        method: "laplacian" or "pca" (fallback).
        iterations: contraction iterations run.
        thickness_ratio: final / initial mean local thickness (NaN for the fallback).
        length_m: arc length spanned by the points.
        notes: what cleaning did (dropped points).
        reason: empty when usable, else why no skeleton.
    """

    nodes: np.ndarray
    points: np.ndarray
    arc_s: np.ndarray
    contracted: np.ndarray
    method: str = ""
    iterations: int = 0
    thickness_ratio: float = float("nan")
    length_m: float = 0.0
    notes: tuple[str, ...] = ()
    reason: str = ""

    @property
    def ok(self) -> bool:
        return not self.reason


def clean_points(points: np.ndarray, decimals: int = 6) -> tuple[np.ndarray, list[str]]:
    """Drop non-finite rows and duplicates (equal after rounding to ``decimals`` metres places).

    Args:
        points: (N, 3) metres.
    Returns:
        (M, 3) float64 points in their original order of first occurrence, and notes.
    """
    notes: list[str] = []
    P = np.asarray(points, dtype=np.float64).reshape(-1, 3)
    finite = np.all(np.isfinite(P), axis=1)
    if not finite.all():
        notes.append(f"dropped {int((~finite).sum())} non-finite points")
        P = P[finite]
    if len(P):
        _, first = np.unique(np.round(P, decimals), axis=0, return_index=True)
        if len(first) < len(P):
            notes.append(f"dropped {len(P) - len(first)} duplicated points")
            P = P[np.sort(first)]
    return P, notes


def keep_main_components(P: np.ndarray, gap_m: float) -> tuple[np.ndarray, int]:
    """Keep the connected components (points linked closer than ``gap_m``) holding at least a quarter
    of the largest one's points; returns the kept points and how many were dropped."""
    if len(P) < 2:
        return P, 0
    n_comp, lab = gap_components(P, gap_m)
    if n_comp == 1:
        return P, 0
    sizes = np.bincount(lab)
    keep = sizes[lab] >= 0.25 * sizes.max()
    return P[keep], int((~keep).sum())


def _knn(P: np.ndarray, k: int) -> np.ndarray:
    """(N, k) indices of each point's k nearest other points."""
    k = min(k, len(P) - 1)
    _, idx = cKDTree(P).query(P, k=k + 1)
    return idx[:, 1:]


def uniform_laplacian(nbr: np.ndarray) -> sp.csr_matrix:
    """Row-normalised uniform Laplacian ``I - D^-1 A`` of the symmetrised kNN graph.

    Args:
        nbr: (N, k) neighbour indices.
    Returns:
        (N, N) sparse matrix; ``L @ P`` is each point minus the mean of its graph neighbours.
    """
    n, k = nbr.shape
    rows = np.repeat(np.arange(n), k)
    A = sp.coo_matrix((np.ones(n * k), (rows, nbr.ravel())), shape=(n, n)).tocsr()
    A = ((A + A.T) > 0).astype(np.float64)
    deg = np.asarray(A.sum(axis=1)).ravel()
    return (sp.identity(n, format="csr") - sp.diags(1.0 / deg) @ A).tocsr()


def dense_laplacian(nbr: np.ndarray) -> np.ndarray:
    """:func:`uniform_laplacian` as a dense (N, N) array, built without scipy.sparse (whose per-call overhead
    was ~2 ms of the ~100-point regions' ~10 ms localization)."""
    n, k = nbr.shape
    A = np.zeros((n, n))
    A[np.repeat(np.arange(n), k), nbr.ravel()] = 1.0
    A = np.maximum(A, A.T)
    L = -(A / A.sum(axis=1, keepdims=True))
    L[np.diag_indices(n)] += 1.0
    return L


def _local_eigenvalues(P: np.ndarray, nbr: np.ndarray) -> np.ndarray:
    """(N, 3) ascending eigenvalues of each point's neighbourhood covariance (self included), m^2."""
    nb = np.concatenate([P[:, None, :], P[nbr]], axis=1)  # (N, k+1, 3)
    d = nb - nb.mean(axis=1, keepdims=True)
    cov = np.einsum("nki,nkj->nij", d, d) / nb.shape[1]
    return np.clip(np.linalg.eigvalsh(cov), 0.0, None)


def contract_points(P: np.ndarray, config: SkeletonConfig) -> tuple[np.ndarray, int, float]:
    """Laplacian-based contraction (module docstring, step 2).

    Args:
        P: (N, 3) cleaned points, N >= 5, metres.
    Returns:
        (contracted (N, 3), iterations, thickness ratio final/initial).
    Raises:
        FloatingPointError / RuntimeError when the solve fails (the caller falls back).
    """
    n = len(P)
    nbr = _knn(P, config.knn)
    dense = n <= _DENSE_MAX
    if dense:
        L = dense_laplacian(nbr)
        LtL_dense = L.T @ L
    else:
        L = uniform_laplacian(nbr)
        LtL = (L.T @ L).tocsc()
    ev0 = _local_eigenvalues(P, nbr)
    area0 = np.sqrt(ev0[:, 1] * ev0[:, 2]) + 1e-18
    thick0 = float(np.mean(np.sqrt(ev0[:, 0] + ev0[:, 1])))
    if thick0 < 1e-6:  # already a thin curve (e.g. collinear points): nothing to contract
        return P.copy(), 0, 0.0
    w_l = config.laplacian_weight_init
    w_h = np.ones(n)
    Q = P.copy()
    ratio = 1.0
    it = 0
    for it in range(1, config.max_iterations + 1):
        rhs = (w_h * w_h)[:, None] * Q
        if dense:  # small regions: a dense Cholesky solve of the same normal equations is faster
            M = (w_l * w_l) * LtL_dense
            M[np.diag_indices(n)] += w_h * w_h
            Q = cho_solve(cho_factor(M), rhs)
        else:
            M = (w_l * w_l) * LtL + sp.diags(w_h * w_h, format="csc")
            Q = splu(M).solve(rhs)
        if not np.all(np.isfinite(Q)):
            raise FloatingPointError("contraction produced non-finite points")
        ev = _local_eigenvalues(Q, nbr)
        ratio = float(np.mean(np.sqrt(ev[:, 0] + ev[:, 1]))) / thick0
        if ratio <= config.thickness_ratio_stop:
            break
        area = np.sqrt(ev[:, 1] * ev[:, 2]) + 1e-18
        w_h = np.clip(np.sqrt(area0 / area), 1.0, config.attraction_weight_max)
        w_l = min(w_l * config.laplacian_weight_growth, config.laplacian_weight_max)
    return Q, it, ratio


def extract_skeleton(points: np.ndarray, config: SkeletonConfig | None = None,
                     min_points: int = 15) -> Skeleton:
    """Skeleton of a target region (module docstring). Never raises for bad input.

    Args:
        points: (N, 3) region points, metres, any frame.
        config: skeleton settings.
        min_points: fewer cleaned points give no skeleton.
    Returns:
        A :class:`Skeleton`; ``reason`` says why not when it is not usable.
    """
    config = config or SkeletonConfig()
    empty = np.zeros((0, 3))
    P, notes = clean_points(points)
    if len(P) >= min_points:
        P, dropped = keep_main_components(P, config.component_gap_m)
        if dropped:
            notes.append(f"dropped {dropped} outlier points")

    def fail(reason: str) -> Skeleton:
        return Skeleton(nodes=empty, points=P, arc_s=np.zeros(len(P)), contracted=P, notes=tuple(notes),
                        reason=reason)

    if len(P) < min_points:
        extra = f" ({'; '.join(notes)})" if notes else ""
        return fail(f"{len(P)} points < {min_points}, no spline{extra}")
    centred = P - P.mean(axis=0)
    _, sv, Vt = np.linalg.svd(centred, full_matrices=False)
    axis = Vt[0]
    proj = centred @ axis
    extent = float(proj.max() - proj.min())
    if extent < config.min_length_m:
        return fail(f"region is a blob ({extent * 1e3:.1f} mm long < {config.min_length_m * 1e3:.0f} mm), "
                    "no spline")
    aspect = float(sv[0] / max(sv[1], 1e-12))
    if aspect < config.min_aspect:
        return fail(f"region is a blob (principal spread ratio {aspect:.2f} < {config.min_aspect:.2f}), "
                    "no spline")
    method, iterations, ratio = "laplacian", 0, float("nan")
    try:
        Q, iterations, ratio = contract_points(P, config)
        s, path_len = order_along_curve(Q)
        if not np.all(np.isfinite(s)) or path_len < 0.5 * extent:
            raise RuntimeError(f"contracted path {path_len * 1e3:.1f} mm < half the extent")
    except (RuntimeError, FloatingPointError, ValueError, IndexError, np.linalg.LinAlgError) as e:
        log.debug("contraction degenerated (%s); principal-axis fallback", e)
        notes.append(f"contraction degenerated ({e}); principal-axis fallback")
        method, Q, s, ratio = "pca", P, proj - proj.min(), float("nan")
    length = float(s.max() - s.min())
    if length < config.min_length_m:
        return fail(f"region is a blob ({length * 1e3:.1f} mm along its skeleton), no spline")
    nodes = bin_nodes(Q if config.node_source == "contracted" else P, s, config.node_spacing_m)
    nodes = extend_ends(nodes, P, s - s.min(), config.node_spacing_m)
    return Skeleton(nodes=nodes, points=P, arc_s=s - s.min(), contracted=Q, method=method,
                    iterations=iterations, thickness_ratio=ratio, length_m=length, notes=tuple(notes))
