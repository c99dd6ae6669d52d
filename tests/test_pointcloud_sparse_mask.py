"""The flying-pixel test of preprocessing (preprocess.sparse_voxel_mask) against its definition written plainly."""

import numpy as np
import pytest

from lapclip.systems.pointcloud import preprocess as pp


def _as_searched(points, weights, size, max_points, ratio):
    """sparse_voxel_mask written plainly: a dict of the voxels' counts, 26 neighbours each."""
    cells = {}
    keys = [tuple(np.floor(p / size).astype(np.int64)) for p in points]
    for k, w in zip(keys, weights):
        cells.setdefault(k, w)  # the first point of a voxel, as the search finds it
    keep = np.ones(len(points), bool)
    for i, (k, w) in enumerate(zip(keys, weights)):
        nb = max([cells.get((k[0] + dx, k[1] + dy, k[2] + dz), 0) for dx in (-1, 0, 1) for dy in (-1, 0, 1)
                  for dz in (-1, 0, 1) if (dx, dy, dz) != (0, 0, 0)])
        keep[i] = not (w <= max_points and (nb == 0 or w < ratio * nb))
    return keep


@pytest.mark.parametrize("path", ["native when built", "numpy"])
def test_sparse_voxel_mask_matches_its_definition(monkeypatch, path):
    if path == "numpy":
        monkeypatch.setattr(pp, "_native", lambda: None)
    rng = np.random.default_rng(0)
    surface = np.vstack([rng.random((1500, 3)) * [0.06, 0.06, 0.01], [[0.01, 0.01, 0.03], [0.05, 0.02, 0.03]]])
    pts, w, _ = pp._voxel_reduce(np.vstack([surface, rng.random((40, 3)) * 0.5]), None, None, 0.003)  # + far pixels
    for max_points, ratio in ((2, 0.0), (3, 0.25), (0, 0.5)):
        got = pp.sparse_voxel_mask(pts, w, 0.003, max_points, ratio)
        assert np.array_equal(got, _as_searched(pts, w, 0.003, max_points, ratio))
        assert (~got).sum() > 0 or max_points == 0
    # two points in one voxel (a mean on a boundary): the first one's count is the voxel's
    dup = np.vstack([pts[:50], pts[:3]])
    wd = np.r_[w[:50], w[:3] + 5]
    assert np.array_equal(pp.sparse_voxel_mask(dup, wd, 0.003, 2, 0.25), _as_searched(dup, wd, 0.003, 2, 0.25))


def test_dense_grid_and_binary_search_agree(monkeypatch):
    monkeypatch.setattr(pp, "_native", lambda: None)  # numpy's two ways (the native one: test_pointcloud_native.py)
    rng = np.random.default_rng(1)
    pts, w, _ = pp._voxel_reduce(np.vstack([rng.random((3000, 3)) * [0.1, 0.1, 0.02], rng.random((60, 3))]),
                                 None, None, 0.003)
    dense = pp.sparse_voxel_mask(pts, w, 0.003, 3, 0.25)
    monkeypatch.setattr(pp, "_DENSE_GRID_MAX_CELLS", 0)
    assert np.array_equal(dense, pp.sparse_voxel_mask(pts, w, 0.003, 3, 0.25))
    assert (~dense).sum() > 0
