"""VesselSpline: arc length, tangents, closest points, frames; skeleton pieces; the fit's smoothing."""

import warnings

import numpy as np
import pytest
from pydrake.math import RigidTransform, RollPitchYaw
from scipy.interpolate import BSpline, splprep

from lapclip.systems.localizer import skeleton as sk
from lapclip.systems.localizer import synthetic as syn
from lapclip.systems.localizer.config import SkeletonConfig
from lapclip.systems.localizer.spline import fit_vessel_spline, orient_nodes

R_ARC, TH = 0.05, 1.2  # circle arc radius (m) and angle (rad)


def arc_nodes(n=40, a0=0.3):
    a = np.linspace(a0, a0 + TH, n)
    return np.stack([R_ARC * np.cos(a), R_ARC * np.sin(a), np.zeros(n)], axis=1), a


@pytest.fixture(scope="module")
def arc():
    nodes, _ = arc_nodes()
    return fit_vessel_spline(nodes, 0.0, "W")


def test_arc_length_table_and_even_sampling(arc):
    assert arc.length == pytest.approx(R_ARC * TH, rel=2e-5)
    P = arc.sample(50)
    gaps = np.linalg.norm(np.diff(P, axis=0), axis=1)
    assert gaps.std() / gaps.mean() < 1e-3  # evenly spaced in arc length, not in the raw parameter
    # a point at arc length s is at angle a0 + s / R on the circle
    s = 0.4 * arc.length
    a = 0.3 + s / R_ARC
    np.testing.assert_allclose(arc.point(s), [R_ARC * np.cos(a), R_ARC * np.sin(a), 0.0], atol=2e-6)
    np.testing.assert_allclose(arc.tangent(s), [-np.sin(a), np.cos(a), 0.0], atol=1e-4)
    assert np.linalg.norm(arc.tangent(np.array([0.0, 0.01]))[1]) == pytest.approx(1.0)


def test_closest_point_is_on_the_curve_not_on_samples(arc):
    a = np.linspace(0.35, 1.45, 23)
    offsets = np.linspace(-0.004, 0.004, 23)
    q = np.stack([(R_ARC + offsets) * np.cos(a), (R_ARC + offsets) * np.sin(a), np.zeros_like(a)], axis=1)
    s, foot, d = arc.closest(q)
    np.testing.assert_allclose(d, np.abs(offsets), atol=2e-6)
    np.testing.assert_allclose(s, R_ARC * (a - 0.3), atol=1e-5)
    s1, f1, d1 = arc.closest_point(q[3])
    assert d1 == pytest.approx(d[3]) and f1.shape == (3,)
    # beyond the end: distance to the end point
    end = arc.point(arc.length)
    far = end + 0.01 * arc.tangent(arc.length)
    assert arc.distance(far[None])[0] == pytest.approx(0.01, abs=1e-5)


def test_transformed_and_reversed(arc):
    X = RigidTransform(RollPitchYaw(0.3, -0.2, 1.1), [0.5, -0.1, 0.2])
    moved = arc.transformed(X, "A")
    assert moved.frame == "A" and moved.length == pytest.approx(arc.length, rel=1e-9)
    for s in (0.0, 0.013, arc.length):
        np.testing.assert_allclose(moved.point(s), X.multiply(arc.point(s)), atol=1e-12)
    rev = arc.reversed()
    np.testing.assert_allclose(rev.point(0.01), arc.point(arc.length - 0.01), atol=1e-9)
    np.testing.assert_allclose(rev.tangent(0.01), -arc.tangent(arc.length - 0.01), atol=1e-9)


def test_orientation_follows_the_course_vector():
    nodes, _ = arc_nodes()
    course = nodes[-1] - nodes[0]
    course /= np.linalg.norm(course)
    a = fit_vessel_spline(nodes, 0.0, course=course)
    b = fit_vessel_spline(nodes[::-1], 0.0, course=course)
    np.testing.assert_allclose(a.point(0.0), b.point(0.0), atol=1e-9)
    assert np.dot(a.point(a.length) - a.point(0.0), course) > 0
    np.testing.assert_array_equal(orient_nodes(nodes, -course), nodes[::-1])


def test_smoothing_is_per_node():
    rng = np.random.default_rng(0)
    for n in (12, 60):
        nodes, _ = arc_nodes(n)
        noisy = nodes + rng.normal(0, 0.0004, nodes.shape)
        s_pp = 1e-7
        spl = fit_vessel_spline(noisy, s_pp)
        assert spl.residual_m <= np.sqrt(s_pp) * 1.001  # RMS bound holds for any node count
        assert spl.n_nodes == n


def test_fitpack_overshoot_guard():
    # noisy nodes (1 mm) at 3 mm spacing: plain splprep with a small s loops far between nodes here
    rng = np.random.default_rng(4)
    nodes = np.stack([np.linspace(0, 0.06, 20), np.zeros(20), np.zeros(20)], 1) + rng.normal(0, 0.001, (20, 3))
    poly = np.sum(np.linalg.norm(np.diff(nodes, axis=0), axis=1))
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        (t, c, k), _ = splprep(nodes.T, s=20 * 1e-7, k=3)
    raw = BSpline(t, np.array(c).T, k)(np.linspace(0, 1, 2001))
    assert np.sum(np.linalg.norm(np.diff(raw, axis=0), axis=1)) > 10 * poly  # the failure being guarded
    spl = fit_vessel_spline(nodes, 1e-7)
    assert spl.length <= 1.1 * poly + 1e-4
    assert spl.distance(nodes).max() < 0.004


def test_fit_rejects_too_few_distinct_nodes():
    with pytest.raises(ValueError):
        fit_vessel_spline(np.zeros((5, 3)), 1e-7)


def test_contraction_thins_a_tube_and_orders_it():
    pts, centre = syn.tube_surface(syn.straight([0.0, 0.0, 0.0], [0.06, 0.0, 0.0]), (0.0, 1.0), radius=0.0025,
                                   p_W_camera=np.array([0.03, 0.0, 1.0]), seed=0)
    P, _ = sk.clean_points(pts)
    Q, iterations, ratio = sk.contract_points(P, SkeletonConfig())
    assert iterations >= 1 and ratio < 0.1
    # contracted points hug the axis far tighter than the surface points
    assert np.abs(Q[:, 1]).mean() < 0.3 * np.abs(P[:, 1]).mean()
    s, length = sk.order_along_curve(Q)
    assert length > 0.045
    assert abs(np.corrcoef(s, P[:, 0])[0, 1]) > 0.99  # arc length follows the tube's axis
    skel = sk.extract_skeleton(pts)
    assert skel.method == "laplacian" and skel.ok
    x = skel.nodes[:, 0]
    assert np.all(np.diff(x) > 0) or np.all(np.diff(x) < 0)  # nodes ordered along the curve


def test_fallback_to_principal_axis(monkeypatch):
    pts, _ = syn.tube_surface(syn.straight([0.0, 0.0, 0.0], [0.05, 0.0, 0.0]), (0.0, 1.0), radius=0.0025,
                              p_W_camera=np.array([0.03, 0.0, 1.0]), seed=0)

    def broken(P, config):
        raise FloatingPointError("singular")

    monkeypatch.setattr(sk, "contract_points", broken)
    s = sk.extract_skeleton(pts)
    assert s.ok and s.method == "pca" and any("fallback" in n for n in s.notes)
    assert len(s.nodes) >= 10


def test_uniform_laplacian_rows():
    P = np.random.default_rng(0).normal(size=(30, 3))
    L = sk.uniform_laplacian(sk._knn(P, 5))
    np.testing.assert_allclose(np.asarray(L.sum(axis=1)).ravel(), 0.0, atol=1e-12)  # constants in the kernel
    assert np.allclose(L.diagonal(), 1.0)
    assert np.array_equal(sk.dense_laplacian(sk._knn(P, 5)), L.toarray())  # the small regions' dense build


def test_outlier_component_dropped():
    pts, _ = syn.tube_surface(syn.straight([0.0, 0.0, 0.0], [0.05, 0.0, 0.0]), (0.0, 1.0), radius=0.0025,
                              p_W_camera=np.array([0.03, 0.0, 1.0]), seed=0)
    stray = np.array([[0.02, 0.05, 0.0], [0.021, 0.05, 0.0]])
    s = sk.extract_skeleton(np.vstack([pts, stray]))
    assert s.ok and any("outlier" in n for n in s.notes) and len(s.points) == len(pts)
