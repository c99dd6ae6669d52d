"""geometry.py's graph steps in C++ (systems/native/geometry_kernels.cpp) against its scipy path: the same
spanning-tree path and arc lengths, the same components and labels, the same projections (to rounding)."""

import numpy as np
import pytest
from native_build import native_kernels_or_skip

from lapclip.systems import geometry as G


@pytest.fixture(scope="module")
def native():
    return native_kernels_or_skip()


def _scipy(monkeypatch):
    monkeypatch.setattr(G, "_native", lambda *arrays: None)


def _curve(rng, n, noise=7e-4, split=False):
    s = np.sort(rng.uniform(0, 1, n))
    Q = np.c_[0.05 * s, 0.01 * np.sin(6 * s), 0.003 * s ** 2] + rng.normal(0, noise, (n, 3))
    if split:  # two far clusters: the 10-NN graph is not connected, every pair is used
        Q[: n // 2] += 0.5
    return Q


CASES = [(2, False), (3, False), (5, False), (12, False), (40, True), (120, False), (300, False), (90, True)]


@pytest.mark.parametrize("n, split", CASES)
def test_order_along_curve_native_equals_scipy(native, monkeypatch, n, split):
    Q = _curve(np.random.default_rng(n), n, split=split)
    s, length = G.order_along_curve(Q)
    _scipy(monkeypatch)
    s_ref, length_ref = G.order_along_curve(Q)
    np.testing.assert_allclose(s, s_ref, rtol=0, atol=1e-15)
    assert length == pytest.approx(length_ref, abs=1e-15)
    assert length > 0.02 or n < 5


@pytest.mark.parametrize("n, gap", [(2, 0.01), (50, 0.002), (300, 0.003), (500, 0.0015)])
def test_gap_components_native_equals_scipy(native, monkeypatch, n, gap):
    rng = np.random.default_rng(n)
    P = np.vstack([_curve(rng, n), rng.uniform(-0.1, 0.1, (n // 10, 3))])
    count, labels = G.gap_components(P, gap)
    _scipy(monkeypatch)
    count_ref, labels_ref = G.gap_components(P, gap)
    assert count == count_ref and np.array_equal(labels, labels_ref)  # labels in the order of first points
    assert 1 <= count <= len(P)


def test_project_onto_polyline_native_equals_numpy(native, monkeypatch):
    rng = np.random.default_rng(7)
    P = _curve(rng, 400, noise=3e-3)
    line = np.vstack([_curve(rng, 30, noise=0), [[0.05, 0.0, 0.0], [0.05, 0.0, 0.0]]])  # a zero-length segment
    s, d = G.project_onto_polyline(P, line)
    s1, d1 = G.project_onto_polyline(P[0], line)
    _scipy(monkeypatch)
    s_ref, d_ref = G.project_onto_polyline(P, line)
    np.testing.assert_allclose(s, s_ref, rtol=0, atol=1e-15)
    np.testing.assert_allclose(d, d_ref, rtol=0, atol=1e-15)
    assert s1[0] == pytest.approx(s_ref[0], abs=1e-15) and d.max() > 1e-3


def test_non_finite_points_take_the_numpy_path(native):
    line = np.array([[0.0, 0, 0], [1.0, 0, 0]])
    s, d = G.project_onto_polyline(np.array([[0.5, np.nan, 0.0], [0.25, 0.1, 0.0]]), line)
    assert np.isnan(d[0]) and s[1] == pytest.approx(0.25) and d[1] == pytest.approx(0.1)
    with pytest.raises(ValueError, match="points must be finite"):
        native.curve_path(np.array([[0.0, 0, 0], [np.inf, 0, 0]]), 10)
    with pytest.raises(ValueError, match=r"\(N, 3\)"):
        native.gap_labels(np.zeros((4, 2)), 0.01)


def test_ties_give_scipys_path(native, monkeypatch):
    """Where rounding or ties decide (points on a lattice, coincident points, a point as near two places of a
    line), the kernels step aside and the results are scipy's and numpy's."""
    rng = np.random.default_rng(3)
    lattice = [np.unique(rng.integers(0, 12, (n, 3)), axis=0) * 1e-3 for n in (30, 60, 120)]
    close = np.array([[.002, .006, 0], [.002, .001, 0], [.006, .003, 0], [.008, .001, 0], [.008, .004, 0],
                      [.009, -.002, 0], [.009, -.002 + 1e-9, 0], [.017, -.002, 0], [.023, -.001, 0],
                      [.031, -.002, 0], [.038, -.001, 0], [.044, 0, 0], [.048, -.003, 0]])
    twins = np.vstack([_curve(rng, 40), _curve(rng, 40)[:5]])
    twins[-5:] = twins[:5]  # coincident points
    sets = [*lattice, close, twins]
    got = [G.order_along_curve(Q) for Q in sets]
    P = np.array([[-0.004999999999999999, 0.035, 0.0]])
    line = np.array([[.01, .02, -.01], [0, .04, -.02], [-.02, .05, -.01], [-.03, .06, .01]])
    proj = G.project_onto_polyline(P, line)
    _scipy(monkeypatch)
    for (s, length), Q in zip(got, sets):
        s_ref, length_ref = G.order_along_curve(Q)
        np.testing.assert_allclose(s, s_ref, rtol=0, atol=1e-15)  # the same path (the projection to rounding)
        assert length == length_ref
    ref = G.project_onto_polyline(P, line)
    assert np.array_equal(proj[0], ref[0]) and np.array_equal(proj[1], ref[1])
