"""lapclip.systems.geometry on its own: polylines, curves through point sets, frames (metres throughout)."""

import numpy as np
import pytest

from lapclip.systems import geometry as g

# An L: 0.1 m along x, then 0.1 m along y.
L_SHAPE = np.array([[0.0, 0.0, 0.0], [0.1, 0.0, 0.0], [0.1, 0.1, 0.0]])


def test_target_length_constants():
    assert g.TARGET_LENGTH_M == 0.060
    assert g.TARGET_HALF_LENGTH_M == 0.030 and 2 * g.TARGET_HALF_LENGTH_M == g.TARGET_LENGTH_M


def test_arc_lengths_and_length():
    np.testing.assert_allclose(g.arc_lengths(L_SHAPE), [0.0, 0.1, 0.2])
    assert g.polyline_length(L_SHAPE) == pytest.approx(0.2)
    assert g.arc_lengths([[1.0, 2.0, 3.0]]).tolist() == [0.0]          # one vertex: no length
    assert g.polyline_length(np.zeros((4, 3))) == 0.0                     # all vertices equal


def test_point_at_arc_length_interpolates_and_clamps():
    np.testing.assert_allclose(g.point_at_arc_length(L_SHAPE, 0.15), [0.1, 0.05, 0.0])
    pts = g.point_at_arc_length(L_SHAPE, [-1.0, 0.05, 5.0])
    assert pts.shape == (3, 3)
    np.testing.assert_allclose(pts, [[0.0, 0.0, 0.0], [0.05, 0.0, 0.0], [0.1, 0.1, 0.0]])
    np.testing.assert_allclose(g.arc_length_middle(L_SHAPE), [0.1, 0.0, 0.0])


def test_resample_by_count_spacing_and_span():
    r = g.resample_polyline(L_SHAPE, 5)
    np.testing.assert_allclose(r, [[0, 0, 0], [0.05, 0, 0], [0.1, 0, 0], [0.1, 0.05, 0], [0.1, 0.1, 0]], atol=1e-15)
    assert len(g.resample_polyline(L_SHAPE, spacing=0.01)) == 21
    assert len(g.resample_polyline(L_SHAPE, spacing=0.1, min_points=20)) == 20
    part = g.resample_polyline(L_SHAPE, 3, start=0.05, stop=0.15)
    np.testing.assert_allclose(part, [[0.05, 0, 0], [0.1, 0, 0], [0.1, 0.05, 0]], atol=1e-15)
    clamped = g.resample_polyline(L_SHAPE, 2, start=-1.0, stop=1.0)   # the span is clamped to [0, length]
    np.testing.assert_allclose(clamped, L_SHAPE[[0, -1]])
    with pytest.raises(ValueError, match="either n or spacing"):
        g.resample_polyline(L_SHAPE)
    with pytest.raises(ValueError, match="either n or spacing"):
        g.resample_polyline(L_SHAPE, 3, spacing=0.01)
    with pytest.raises(ValueError, match="spacing"):
        g.resample_polyline(L_SHAPE, spacing=0.0)


def test_subdivide_keeps_vertices_and_bounds_the_step():
    d = g.subdivide_polyline(L_SHAPE, 0.03)
    assert len(d) == 1 + 4 + 4                                  # 0.1 m / 0.03 m -> 4 pieces per segment
    for v in L_SHAPE:
        assert np.min(np.linalg.norm(d - v, axis=1)) == 0.0
    assert np.max(np.linalg.norm(np.diff(d, axis=0), axis=1)) <= 0.03
    np.testing.assert_array_equal(g.subdivide_polyline(L_SHAPE[:1], 0.01), L_SHAPE[:1])
    with pytest.raises(ValueError, match="max_step"):
        g.subdivide_polyline(L_SHAPE, -1.0)


def test_project_onto_a_known_polyline():
    pts = np.array([[0.05, 0.01, 0.0], [0.12, 0.05, 0.0], [0.1, 0.1, 0.02]])
    s, d = g.project_onto_polyline(pts, L_SHAPE)
    np.testing.assert_allclose(s, [0.05, 0.15, 0.2])
    np.testing.assert_allclose(d, [0.01, 0.02, 0.02])


def test_project_beyond_the_ends_and_single_points():
    s, d = g.project_onto_polyline(np.array([[-0.01, 0.0, 0.0], [0.1, 0.13, 0.0]]), L_SHAPE)
    np.testing.assert_allclose(s, [0.0, 0.2])
    np.testing.assert_allclose(d, [0.01, 0.03])
    s, d = g.project_onto_polyline([0.03, 0.0, 0.004], L_SHAPE)       # one (3,) point
    assert s.shape == d.shape == (1,) and s[0] == pytest.approx(0.03) and d[0] == pytest.approx(0.004)
    s, d = g.project_onto_polyline(np.zeros((0, 3)), L_SHAPE)
    assert s.shape == d.shape == (0,)


def test_project_degenerate_polylines():
    # A repeated vertex (zero-length segment) changes nothing.
    rep = np.insert(L_SHAPE, 1, L_SHAPE[1], axis=0)
    pts = np.random.default_rng(0).uniform(-0.05, 0.15, (50, 3))
    np.testing.assert_allclose(g.project_onto_polyline(pts, rep), g.project_onto_polyline(pts, L_SHAPE), atol=1e-15)
    # All vertices equal: every point projects to arc length 0 at its distance from that vertex.
    s, d = g.project_onto_polyline(pts, np.ones((3, 3)))
    np.testing.assert_array_equal(s, 0.0)
    np.testing.assert_allclose(d, np.linalg.norm(pts - 1.0, axis=1))


def test_project_chunks_give_the_same_answer(monkeypatch):
    rng = np.random.default_rng(1)
    line = np.cumsum(rng.normal(0.0, 0.003, (40, 3)), axis=0)
    pts = line[rng.integers(0, 40, 300)] + rng.normal(0.0, 0.002, (300, 3))
    whole = g.project_onto_polyline(pts, line)
    monkeypatch.setattr(g, "_PAIRS_PER_CHUNK", 100)                  # a few points per chunk
    chunked = g.project_onto_polyline(pts, line)
    np.testing.assert_array_equal(whole[0], chunked[0])
    np.testing.assert_array_equal(whole[1], chunked[1])


def test_project_onto_samples_is_quantised():
    pts = np.array([[0.0123, 0.004, 0.0], [0.1, 0.0777, 0.0]])
    s, d = g.project_onto_polyline(pts, L_SHAPE, samples=21)         # samples every 0.01 m
    np.testing.assert_allclose(s, [0.01, 0.18])
    np.testing.assert_allclose(d, [np.hypot(0.0023, 0.004), 0.0023], atol=1e-12)
    with pytest.raises(ValueError, match="samples"):
        g.project_onto_polyline(pts, L_SHAPE, samples=1)


@pytest.mark.parametrize("polyline", [np.zeros((3, 2)), np.zeros((1, 3)), np.zeros(3), np.zeros((2, 3, 1))])
def test_bad_polyline_shapes_raise(polyline):
    with pytest.raises(ValueError, match=r"polyline must be an \(M, 3\) array"):
        g.project_onto_polyline(np.zeros((2, 3)), polyline)


@pytest.mark.parametrize("points", [np.zeros((4, 2)), np.zeros((2, 2, 3)), np.zeros(4)])
def test_bad_point_shapes_raise(points):
    with pytest.raises(ValueError, match=r"points must be an \(N, 3\) array"):
        g.project_onto_polyline(points, L_SHAPE)


def test_min_curvature_radius():
    a = np.linspace(0.0, np.pi, 200)
    arc = np.stack([0.02 * np.cos(a), 0.02 * np.sin(a), np.zeros_like(a)], axis=1)
    assert g.min_curvature_radius(arc) == pytest.approx(0.02, rel=1e-3)
    assert g.min_curvature_radius(L_SHAPE[:2]) == np.inf
    assert g.min_curvature_radius(np.linspace([0, 0, 0], [0.1, 0, 0], 10)) == np.inf


def test_gap_components():
    pts = np.concatenate([np.linspace([0, 0, 0], [0.01, 0, 0], 11), np.linspace([0.05, 0, 0], [0.06, 0, 0], 11)])
    n, labels = g.gap_components(pts, 0.0015)
    assert n == 2 and len(set(labels[:11])) == 1 and len(set(labels[11:])) == 1 and labels[0] != labels[-1]


def test_order_along_curve_recovers_the_arc_length():
    rng = np.random.default_rng(2)
    a = rng.permutation(np.linspace(0.0, 1.0, 80))
    pts = np.stack([0.05 * np.cos(a), 0.05 * np.sin(a), np.zeros_like(a)], axis=1)
    s, length = g.order_along_curve(pts)
    true_s = 0.05 * a
    if np.corrcoef(s, true_s)[0, 1] < 0:                             # the direction is arbitrary
        s = s.max() - s
    np.testing.assert_allclose(s, true_s, atol=5e-4)
    assert length == pytest.approx(0.05, abs=1e-3)


def test_bin_nodes_and_extend_ends():
    x = np.linspace(0.0, 0.04, 41)
    pts = np.stack([x, np.zeros_like(x), np.zeros_like(x)], axis=1)
    nodes = g.bin_nodes(pts, x, 0.01)
    assert len(nodes) == 4 and np.all(np.diff(nodes[:, 0]) > 0)
    assert nodes[0, 0] == pytest.approx(0.0045) and nodes[-1, 0] == pytest.approx(0.035)   # [0, 10) mm, [30, 40] mm
    longer = g.extend_ends(nodes, pts, x, 0.01)
    np.testing.assert_allclose(longer[[0, -1], 0], [0.0, 0.04], atol=1e-12)
    np.testing.assert_array_equal(g.extend_ends(nodes[:2], pts, x, 0.01), nodes[:2])   # too short to extend


def test_look_at_pose():
    X = g.look_at_pose([1.5, 0.25, 0.95], [0.6, 0.0, 0.04])
    R = X.rotation().matrix()
    z = np.array([0.6, 0.0, 0.04]) - [1.5, 0.25, 0.95]
    np.testing.assert_allclose(R[:, 2], z / np.linalg.norm(z))
    assert abs(R[2, 0]) < 1e-12 and R[2, 1] < 0 and np.isclose(np.linalg.det(R), 1.0)
    down = g.look_at_pose([0.0, 0.0, 1.0], [0.0, 0.0, 0.0]).rotation().matrix()   # along up: still a frame
    np.testing.assert_allclose(down.T @ down, np.eye(3), atol=1e-12)
    np.testing.assert_allclose(down[:, 2], [0.0, 0.0, -1.0])
    with pytest.raises(ValueError, match="coincide"):
        g.look_at_pose([0.1, 0.2, 0.3], [0.1, 0.2, 0.3])


def test_rotation_minimizing_frames_are_orthonormal_and_follow_the_curve():
    a = np.linspace(0.0, 4 * np.pi, 300)
    helix = np.stack([0.01 * a, 0.02 * np.cos(a), 0.02 * np.sin(a)], axis=1)
    T, N, B = g.rotation_minimizing_frames(helix)
    for v in (T, N, B):
        np.testing.assert_allclose(np.linalg.norm(v, axis=1), 1.0)
    np.testing.assert_allclose(np.einsum("ij,ij->i", T, N), 0.0, atol=1e-12)
    np.testing.assert_allclose(np.cross(T, N), B, atol=1e-12)
    chord = np.diff(helix, axis=0)
    assert np.all(np.einsum("ij,ij->i", T[:-1], chord) > 0)
    with pytest.raises(ValueError, match="M >= 2"):
        g.rotation_minimizing_frames(helix[:1])


def test_voxel_means():
    pts = np.array([[0.001, 0.001, 0.0], [0.002, 0.003, 0.0], [0.012, 0.0, 0.0], [-0.001, 0.0, 0.0]])
    np.testing.assert_allclose(g.voxel_means(pts, 0.01), [[-0.001, 0.0, 0.0], [0.0015, 0.002, 0.0],
                                                          [0.012, 0.0, 0.0]])
    assert g.voxel_means(np.zeros((0, 3)), 0.01).shape == (0, 3)
    with pytest.raises(ValueError, match="size"):
        g.voxel_means(pts, 0.0)
