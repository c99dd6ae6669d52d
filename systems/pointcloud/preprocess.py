"""The paper's point-cloud preprocessing, in metres (docs/reference/seed-code.md "Preprocessing").

Reference order: crop to the workspace -> statistical outlier removal (50 neighbours, 2.0 std) ->
RANSAC table-plane removal (0.01 m, ransac_n 10, 1000 iterations) -> 3 mm voxel grid (mean position,
majority label, ties to the lower id).

Our order, for speed on millions of raw camera points (documented reordering):

1. crop (vectorized numpy, in W or C; also drops NaN/inf points);
2. a *pre-voxel* grid of ``prevoxel_size`` (default 3 mm, the final grid itself; 1.5 or 1 mm also nest
   exactly in the 3 mm grid, at 1.6-2.4x the time). Grids are anchored at integer multiples of their
   size in frame C. Each pre-voxel keeps its point count, coordinate sum and per-class label counts;
3. RANSAC table-plane removal, removal of flying-pixel pre-voxels (at most ``isolated_max_points`` raw
   points and no occupied neighbour among 26, or fewer than ``isolated_ratio`` times the points of the
   fullest neighbour; see :func:`sparse_voxel_mask`), then statistical outlier removal, on the
   pre-voxel means. Table first:
   the table is most of the cropped points and the k-NN search of the outlier removal is the costliest
   step; RANSAC on ``plane_sample_points`` (1500) sampled points is unaffected by 0.1 % outliers. The
   outlier removal uses ``outlier_neighbors_prevoxel`` (12) neighbours there, because 50 neighbours of
   3 mm voxels span ~12 mm and strip the thin vessels, whereas 50 raw Zivid points span ~2 mm
   (measured on a rendered scene: all vessel voxels kept, ~88 % of outlier voxels removed);
4. the 3 mm grid reduces the surviving pre-voxels with their counts: each voxel's position is the exact
   mean of its raw points and its label the exact majority of its raw points' labels (ties to the
   lower id).

So steps 2-4 equal the reference's voxel grid of the points that survive the filters; only the
filters' decisions are taken per pre-voxel rather than per raw point. ``prevoxel_size = 0`` runs the
filters on raw points (reference semantics, ~10-40x slower).

The table plane is *fitted* with a tight RANSAC band (``plane_fit_distance``, 2 mm: the camera is
precise to 0.1 mm and the table is flat), refined by least squares, and the points within
``plane_distance`` (the reference's 10 mm) of it are *removed*. With the reference's single 10 mm band
for both, RANSAC on our low, flat synthetic livers preferred planes tilted 2-7 deg that cut through
table and liver 1-5 cm above the table (measured), stripping low vessels. The plane is removed only if
its normal is within ``plane_max_tilt_deg`` of W's +z, its height in W lies in
[``plane_height_min``, ``plane_height_max``] and it holds at least ``plane_min_fraction`` of the
points, so a scene without a visible table keeps its largest flat organ. RANSAC is deterministic: the
sample and open3d's RNG (``open3d.utility.random.seed``) are seeded by ``seed``.

Cost (2-core machine, one thread, CPU time): ~40 ms for a 480x300 synthetic capture (137k raw points)
or a 960x600 bench capture (540k), ~130 ms for a full 1920x1200 capture (2.2M) on the numpy path. Where
the native kernels are built (systems/native/cloud_kernels.cpp), the pre-voxel grid of the cropped rows is one
C++ pass over the capture, and the flying-pixel test's neighbour search, the plane's least-squares steps
and the statistical outlier removal (open3d's, on a k-d tree of ours) run there too, with the same
results (tests/test_pointcloud_native.py): the bench capture ~18 ms where the numpy and open3d path takes
~55 ms in the same minute.
"""

from __future__ import annotations

import numpy as np
from pydrake.math import RigidTransform

from lapclip.systems.pointcloud.config import PreprocessConfig
from lapclip.systems.types import NUM_CLASSES


def _o3d():
    import open3d as o3d  # lazy: heavy import
    return o3d


def _native():
    """The native kernels (systems/native/cloud_kernels.cpp) or None: the numpy path computes the same."""
    from lapclip.systems.native import kernels

    return kernels()


def _crop_transform(X_WC: RigidTransform, config: PreprocessConfig) -> np.ndarray:
    """(4, 4): from C to the crop box's frame."""
    if config.crop_frame == "W":
        return X_WC.GetAsMatrix4()
    if config.crop_frame == "C":
        return np.eye(4)
    raise ValueError(f"crop_frame must be 'W' or 'C', got {config.crop_frame!r}")


def crop_mask(points_C: np.ndarray, X_WC: RigidTransform, config: PreprocessConfig) -> np.ndarray:
    """(N,) bool: points (N, 3) m in C that lie inside the config's crop box (in W or C)."""
    lo = np.asarray(config.crop_min, np.float64)
    hi = np.asarray(config.crop_max, np.float64)
    pts = np.asarray(points_C)
    T = _crop_transform(X_WC, config)
    dt = pts.dtype if pts.dtype in (np.float32, np.float64) else np.float64
    pts = pts.astype(dt, copy=False)
    T = T.astype(dt)
    mask = np.ones(len(pts), bool)
    if not (np.all(np.isfinite(lo)) and np.all(np.isfinite(hi))):  # an open box would let inf through
        mask &= np.all(np.isfinite(pts), axis=1)
    with np.errstate(invalid="ignore", over="ignore"):
        for k in range(3):  # per axis, a matrix-vector product over the contiguous rows (3.5x faster
            c = pts @ T[k, :3]  # than elementwise column arithmetic, and than one (N,3)x(3,3) product)
            c += T[k, 3]
            mask &= (c >= lo[k]) & (c <= hi[k])   # NaN rows compare False: dropped
    return mask


def _voxel_reduce(points: np.ndarray, weights: np.ndarray | None, label_counts: np.ndarray | None,
                  size: float, labels: np.ndarray | None = None):
    """Reduce weighted points to one per voxel of ``size`` (grid anchored at multiples of size).

    Args:
        points: (N, 3) mean positions, m. weights: (N,) point counts (None: all 1).
        label_counts: (N, 7) per-class counts, or None; labels: (N,) class ids of single points
            (alternative to label_counts, faster).

    Returns:
        (means (V, 3) float64, weights (V,), label_counts (V, 7) or None), voxels in key order.
    """
    if len(points) == 0:
        lc = (None if label_counts is None and labels is None
              else np.zeros((0, NUM_CLASSES), np.int64))
        return np.zeros((0, 3)), np.zeros(0, np.int64), lc
    cols = []
    for k in range(3):  # column-wise: reductions over a (N, 3) array's short axis are slow
        c = np.floor(points[:, k] / size).astype(np.int64)
        c -= c.min()
        cols.append(c)
    dims = [int(c.max()) + 1 for c in cols]
    key = (cols[0] * dims[1] + cols[1]) * dims[2] + cols[2]
    n_cells = int(dims[0] * dims[1] * dims[2])
    if n_cells <= 1 << 26:  # occupancy bitmap (<= 64 MB) instead of a sort; same key order
        occupied = np.zeros(n_cells, bool)
        occupied[key] = True
        uniq = np.flatnonzero(occupied)
        v = len(uniq)
        if n_cells <= 1 << 24:  # a cell -> voxel table (int32, <= 64 MB, only occupied cells written:
            lut = np.empty(n_cells, np.int32)  # 2 ms for a bench capture, where searchsorted takes 5)
            lut[uniq] = np.arange(v, dtype=np.int32)
            inv = lut[key]
        else:
            inv = np.searchsorted(uniq, key)
    else:
        _, inv = np.unique(key, return_inverse=True)
        v = int(inv.max()) + 1
    if weights is None:
        w = np.bincount(inv, minlength=v).astype(np.float64)
        sums = np.stack([np.bincount(inv, weights=points[:, k], minlength=v) for k in range(3)], axis=1)
    else:
        w = np.bincount(inv, weights=weights, minlength=v)
        sums = np.stack([np.bincount(inv, weights=points[:, k] * weights, minlength=v)
                         for k in range(3)], axis=1)
    means = sums / w[:, None]
    lc = None
    if labels is not None:
        lab = np.asarray(labels).astype(np.int64)
        lc = np.bincount(inv * NUM_CLASSES + lab, minlength=v * NUM_CLASSES).reshape(v, NUM_CLASSES)
    elif label_counts is not None:
        flat = np.bincount((inv[:, None] * NUM_CLASSES + np.arange(NUM_CLASSES)).ravel(),
                           weights=label_counts.ravel(), minlength=v * NUM_CLASSES)
        lc = np.rint(flat).astype(np.int64).reshape(v, NUM_CLASSES)
    return means, np.rint(w).astype(np.int64), lc


def _check_labels(labels: np.ndarray) -> np.ndarray:
    lab = np.asarray(labels).astype(np.int64)
    if len(lab) and (lab.min() < 0 or lab.max() >= NUM_CLASSES):
        raise ValueError(f"labels must be in [0, {NUM_CLASSES}), got range [{lab.min()}, {lab.max()}]")
    return lab


def voxel_grid(points: np.ndarray, labels: np.ndarray | None, size: float):
    """Voxel-grid downsampling: mean position and majority label (ties to the lower id) per voxel.

    The grid is anchored at integer multiples of ``size`` in the points' frame.

    Args:
        points: (N, 3) m. labels: (N,) class ids or None. size: voxel edge, m.

    Returns:
        points (V, 3) float32 and labels (V,) uint8 (or None), ordered by voxel key.
    """
    pts = np.asarray(points, np.float64).reshape(-1, 3)
    lab = None if labels is None else _check_labels(labels)
    means, _, lc = _voxel_reduce(pts, None, None, size, labels=lab)
    return means.astype(np.float32), (None if lc is None else np.argmax(lc, axis=1).astype(np.uint8))


# Largest padded bounding grid sparse_voxel_mask keeps as a dense array of counts (8 bytes a cell: 128 MB).
_DENSE_GRID_MAX_CELLS = 1 << 24


def sparse_voxel_mask(points: np.ndarray, weights: np.ndarray, size: float, max_points: int,
                      ratio: float) -> np.ndarray:
    """(N,) bool: False for flying-pixel voxels among pre-voxel means (one point per voxel of ``size``).

    A voxel holding at most ``max_points`` raw points (``weights``) is dropped when none of its 26
    neighbours is occupied, or (``ratio`` > 0) when it holds fewer than ``ratio`` times the raw points
    of its fullest neighbour. Flying pixels are single points: far from surfaces they are mostly
    isolated voxels. Measured with 0.1 % outliers (synthetic views, 3 samples): the isolation test and
    the statistical removal leave ~0.1 % outlier voxels at 480x300, ~1 % at 960x600, but ~7 % at
    1920x1200, where the outliers are so many that a third of them have an outlier neighbour.
    """
    keep = np.ones(len(points), bool)
    if max_points <= 0 or len(points) == 0:
        return keep
    w = np.asarray(weights)
    native = _native() if w.dtype == np.int64 and np.asarray(points).dtype == np.float64 else None
    max_nb = None if native is None else native.voxel_neighbour_max(  # z columns of cells (~1 ms where the
        np.ascontiguousarray(points, np.float64), w, float(size))       # dense grid below takes ~5)
    if max_nb is not None:
        return ~((w <= max_points) & ((max_nb == 0) | (w < ratio * max_nb)))
    cols = [np.floor(points[:, k] / size).astype(np.int64) for k in range(3)]
    cols = [c - c.min() + 1 for c in cols]                 # one empty layer on each side
    dims = [int(c.max()) + 2 for c in cols]
    key = (cols[0] * dims[1] + cols[1]) * dims[2] + cols[2]
    offsets = [(dx * dims[1] + dy) * dims[2] + dz for dx in (-1, 0, 1) for dy in (-1, 0, 1) for dz in (-1, 0, 1)
               if (dx, dy, dz) != (0, 0, 0)]
    n_cells = int(dims[0] * dims[1] * dims[2])
    if n_cells <= _DENSE_GRID_MAX_CELLS:
        # A dense grid of the voxels' counts (each voxel's first point's, as the search below finds it):
        # 26 gathers instead of 26 binary searches (7 ms -> ~1 ms on a 7,000-voxel capture; the same mask).
        uniq, first = np.unique(key, return_index=True)
        grid = np.zeros(n_cells, w.dtype)
        grid[uniq] = w[first]
        max_nb = np.zeros(len(points), w.dtype)
        for off in offsets:
            np.maximum(max_nb, grid[key + off], out=max_nb)
    else:
        max_nb = np.zeros(len(points), w.dtype)
        order = np.argsort(key, kind="stable")
        skey, sw = key[order], w[order]
        nb_sorted = np.zeros(len(points), w.dtype)
        for off in offsets:  # in key order: sorted needles make each binary search start where the last ended
            k2 = skey + off
            i = np.minimum(np.searchsorted(skey, k2), len(skey) - 1)
            np.maximum(nb_sorted, np.where(skey[i] == k2, sw[i], 0), out=nb_sorted)
        max_nb[order] = nb_sorted
    sparse = (w <= max_points) & ((max_nb == 0) | (w < ratio * max_nb))
    return ~sparse


def statistical_outlier_mask(points: np.ndarray, neighbors: int, std_ratio: float) -> np.ndarray:
    """(N,) bool inliers of open3d's statistical outlier removal (mean distance to ``neighbors``)."""
    if neighbors <= 0 or len(points) <= neighbors:
        return np.ones(len(points), bool)
    pts = np.ascontiguousarray(points, np.float64)
    native = _native() if std_ratio > 0 and np.isfinite(pts).all() else None  # (open3d refuses ratios <= 0)
    if native is not None:  # the same distances and sums on a k-d tree of ours: the same mask, ~30 % faster
        return native.outlier_inliers(pts, int(neighbors), float(std_ratio))
    o3d = _o3d()
    pcd = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(np.asarray(points, np.float64)))
    _, idx = pcd.remove_statistical_outlier(nb_neighbors=int(neighbors), std_ratio=float(std_ratio))
    mask = np.zeros(len(points), bool)
    mask[np.asarray(idx, np.int64)] = True
    return mask


def refine_plane(points: np.ndarray, plane: np.ndarray, distance: float, steps: int = 4) -> np.ndarray:
    """Refit a RANSAC plane (4,) to its inliers by least squares, shrinking the inlier band from
    ``distance`` to ``distance / 16`` over ``steps`` (so a plane that a thick band let tilt across
    the table and a low organ settles on the dominant flat surface, the table). Returns (4,) with a
    unit normal."""
    plane = plane / max(np.linalg.norm(plane[:3]), 1e-12)
    native = _native() if len(points) > 1000 else None  # two passes in C++ instead of six numpy operators
    if native is not None:
        points = np.ascontiguousarray(points, np.float64)
    for k in range(steps):
        band = distance / (2.0 ** (k * 4 / max(steps - 1, 1)))
        if native is not None:  # (numpy's band: the same points in it)
            count, c, scatter = native.plane_band_moments(points, np.abs(points @ plane[:3] + plane[3]) <= band)
        else:
            inl = points[np.abs(points @ plane[:3] + plane[3]) <= band]
            count = len(inl)
            if count >= 3:
                c = inl.mean(axis=0)
                d = inl - c
                scatter = d.T @ d
        if count < 3:
            break
        n = np.linalg.eigh(scatter)[1][:, 0]  # least-variance direction (3x3 scatter: 10x cheaper than an SVD)
        if n @ plane[:3] < 0:
            n = -n
        plane = np.r_[n, -n @ c]
    return plane


def fit_table_plane(points_C: np.ndarray, X_WC: RigidTransform, config: PreprocessConfig):
    """RANSAC plane of the table: (4,) plane (a, b, c, d) in C with unit normal, or None.

    open3d's segment_plane runs on a seeded random subset of at most ``plane_sample_points`` points
    (its cost is points x iterations; the plane of a table that fills a good part of the view is
    found as well from a few thousand points), then refined on all points by :func:`refine_plane`.
    The plane is refused (None) when its normal is more
    than ``plane_max_tilt_deg`` from W's +z.
    """
    if not config.remove_plane or len(points_C) < max(config.plane_ransac_n, 3) * 2:
        return None
    o3d = _o3d()
    pts = np.asarray(points_C, np.float64)
    if config.plane_sample_points and len(pts) > config.plane_sample_points:
        rng = np.random.default_rng(config.seed)
        pts = pts[np.sort(rng.choice(len(pts), config.plane_sample_points, replace=False))]
    o3d.utility.random.seed(int(config.seed))
    pcd = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(pts))
    plane, _ = pcd.segment_plane(distance_threshold=float(config.plane_fit_distance),
                                 ransac_n=int(config.plane_ransac_n),
                                 num_iterations=int(config.plane_iterations))
    plane = refine_plane(np.asarray(points_C, np.float64), np.asarray(plane, np.float64),
                         config.plane_fit_distance)
    n_W = X_WC.rotation().matrix() @ plane[:3]
    tilt = np.degrees(np.arccos(min(1.0, abs(n_W[2]))))
    if tilt > config.plane_max_tilt_deg:
        return None
    if config.plane_height_min < config.plane_height_max:
        # height in W of the plane's point closest to the crop box centre (through the camera origin)
        p_C = -plane[3] * plane[:3]
        z_W = (X_WC @ p_C.reshape(3, 1))[2, 0]
        if not config.plane_height_min <= z_W <= config.plane_height_max:
            return None
    return plane


def table_plane_mask(points_C: np.ndarray, X_WC: RigidTransform, config: PreprocessConfig):
    """(N,) bool of the points to keep after table-plane removal, and the plane (4,) in C or None.

    Points within ``plane_distance`` of the fitted plane are removed when they are at least
    ``plane_min_fraction`` of all points; otherwise nothing is removed.
    """
    keep = np.ones(len(points_C), bool)
    plane = fit_table_plane(points_C, X_WC, config)
    if plane is None:
        return keep, None
    inlier = np.abs(np.asarray(points_C, np.float64) @ plane[:3] + plane[3]) <= config.plane_distance
    if inlier.sum() < config.plane_min_fraction * len(points_C):
        return keep, None
    return ~inlier, plane


def _native_crop_prevoxel(pts: np.ndarray, labels, X_WC: RigidTransform, config: PreprocessConfig):
    """crop_mask then _voxel_reduce at ``prevoxel_size``, the reduction in one C++ pass over the capture (the
    same voxels, sums and counts; 3x faster on a bench capture), or None where the numpy path must run (no
    native kernels, another dtype, labels out of range, a grid too large for its bitmap). The crop stays
    crop_mask's own."""
    native = _native() if pts.dtype in (np.float32, np.float64) else None
    if native is None:
        return None
    keep = crop_mask(pts, X_WC, config)
    lab = None if labels is None else np.asarray(labels).astype(np.int64, copy=False)
    out = native.masked_prevoxel(np.ascontiguousarray(pts), keep, float(config.prevoxel_size), lab)
    return None if out is None else out[:3]


def preprocess(points_C: np.ndarray, labels: np.ndarray | None, X_WC: RigidTransform,
               config: PreprocessConfig) -> tuple[np.ndarray, np.ndarray | None]:
    """Crop, outlier removal, table removal and 3 mm voxel grid (see the module docstring).

    Args:
        points_C: (N, 3) float, m, camera frame C (raw capture; NaN/inf rows are dropped).
        labels: (N,) 7-class ids or None.
        X_WC: camera pose in W (used by the W crop box and the table-normal check).
        config: PreprocessConfig.

    Returns:
        points (V, 3) float32 m in C and labels (V,) uint8 (None if labels was None).
    """
    pts = np.asarray(points_C).reshape(-1, 3)
    if labels is not None and len(labels) != len(pts):
        raise ValueError(f"labels ({len(labels)}) and points ({len(pts)}) differ in length")
    if config.voxel_size <= 0:
        raise ValueError(f"voxel_size must be > 0, got {config.voxel_size}")
    pre = config.prevoxel_size
    if pre > 0:
        ratio = config.voxel_size / pre
        if abs(ratio - round(ratio)) > 1e-6:
            raise ValueError(f"voxel_size ({config.voxel_size}) must be an integer multiple of "
                             f"prevoxel_size ({pre})")
    reduced = _native_crop_prevoxel(pts, labels, X_WC, config) if pre > 0 else None
    if reduced is None:
        keep = crop_mask(pts, X_WC, config)  # also drops NaN/inf rows
        pts = pts[keep].astype(np.float64)
        lab = None if labels is None else _check_labels(np.asarray(labels)[keep])
        if pre > 0:
            reduced = _voxel_reduce(pts, None, None, pre, labels=lab)
        else:
            lc = None if lab is None else np.eye(NUM_CLASSES, dtype=np.int64)[lab]
            reduced = pts, np.ones(len(pts), np.int64), lc
    pts, w, lc = reduced
    # table removal before outlier removal, so that the k-NN search skips the table's many points
    m, _ = table_plane_mask(pts, X_WC, config)
    if pre > 0:
        sel = np.flatnonzero(m)
        m[sel[~sparse_voxel_mask(pts[sel], w[sel], pre, config.isolated_max_points,
                                 config.isolated_ratio)]] = False
    k = config.outlier_neighbors_prevoxel if pre > 0 else config.outlier_neighbors
    m[np.flatnonzero(m)[~statistical_outlier_mask(pts[m], k, config.outlier_std_ratio)]] = False
    pts, w = pts[m], w[m]
    lc = None if lc is None else lc[m]
    if pre > 0 and abs(pre - config.voxel_size) < 1e-12:
        means = pts
    else:
        means, _, lc = _voxel_reduce(pts, w.astype(np.float64), lc, config.voxel_size)
    out_labels = None if lc is None else np.argmax(lc, axis=1).astype(np.uint8)
    return means.astype(np.float32), out_labels
