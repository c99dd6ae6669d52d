"""Tests of the phantom's numpy mesh helpers: primitives, checks, ray casting, OBJ/PLY reading."""

import numpy as np
import pytest

from lapclip.models.phantom.mesh import (
    DisplacementField,
    MeshError,
    TriMesh,
    box,
    check_mesh,
    icosphere,
    points_inside,
    ray_hits,
    torus,
    tube,
)
from lapclip.models.phantom.mesh_io import obj_text, read_mesh, read_obj


def _brute_hits(o, d, mesh, t_max=np.inf):
    out = []
    for oi, di in zip(o, d):
        n = 0
        for a, b, c in mesh.vertices[mesh.faces]:
            e1, e2 = b - a, c - a
            p = np.cross(di, e2)
            det = p @ e1
            if abs(det) < 1e-20:
                continue
            tv = oi - a
            u = tv @ p / det
            q = np.cross(tv, e1)
            v = di @ q / det
            t = e2 @ q / det
            n += (u >= 0) and (v >= 0) and (u + v <= 1) and (1e-9 < t < t_max)
        out.append(n)
    return np.array(out)


def test_primitives_are_closed_and_outward():
    c = np.stack([np.linspace(0, 0.1, 30), 0.01 * np.sin(np.linspace(0, 3, 30)), np.zeros(30)], 1)
    for m, volume in ((icosphere(3), 4 / 3 * np.pi), (box((0.1, 0.2, 0.3)), 0.006),
                      (torus(0.03, 0.005), 2 * np.pi ** 2 * 0.03 * 0.005 ** 2),
                      (tube(c, 0.002), None)):
        check_mesh(m, m.name, closed=True)
        if volume is not None:
            assert m.volume == pytest.approx(volume, rel=0.06)  # polygonal cross-sections
    t = tube(c, 0.002)
    length = np.sum(np.linalg.norm(np.diff(c, axis=0), axis=1))
    assert t.volume == pytest.approx(np.pi * 0.002 ** 2 * length, rel=0.03)


def test_check_mesh_rejects_bad_meshes():
    s = icosphere(1)
    with pytest.raises(MeshError, match="empty"):
        check_mesh(TriMesh(np.zeros((0, 3)), np.zeros((0, 3), int), "e"), "e.obj")
    with pytest.raises(MeshError, match="inwards"):
        check_mesh(TriMesh(s.vertices, s.faces[:, ::-1], "inv"), "inv.obj", closed=True)
    with pytest.raises(MeshError, match="not closed"):
        check_mesh(TriMesh(s.vertices, s.faces[1:], "open"), "open.obj", closed=True)
    check_mesh(TriMesh(s.vertices, s.faces[1:], "open"), "open.obj")  # fine for rendering
    bad = s.vertices.copy()
    bad[3] = np.nan
    with pytest.raises(MeshError, match="NaN"):
        check_mesh(TriMesh(bad, s.faces), "nan.obj")
    with pytest.raises(MeshError, match="out of range"):
        check_mesh(TriMesh(s.vertices, s.faces + 1000), "idx.obj")


@pytest.mark.parametrize("towards", [None, np.array([3.0, 2.0, 5.0])])
def test_ray_hits_matches_brute_force(towards):
    sphere = icosphere(2).transformed(np.eye(3), [0.1, -0.2, 0.3])
    rng = np.random.default_rng(0)
    o = rng.uniform(-1.2, 1.2, (60, 3)) + [0.1, -0.2, 0.3]
    if towards is None:
        d = np.array([0.0, 0.2, 1.0])
        got = ray_hits(o, d, sphere)
        ref = _brute_hits(o, np.tile(d, (len(o), 1)), sphere)
    else:
        got = ray_hits(o, None, sphere, towards=towards)
        ref = _brute_hits(o, towards - o, sphere, t_max=1.0)
    np.testing.assert_array_equal(got, ref)
    assert 0 < np.count_nonzero(ref) < len(o)


def test_points_inside():
    s = icosphere(3)
    p = np.array([[0, 0, 0], [0.5, 0.3, -0.2], [1.2, 0, 0], [0, -2, 0.1]], float)
    assert points_inside(p, s).tolist() == [True, True, False, False]


def test_displacement_field_is_bounded_and_smooth():
    f = DisplacementField(np.random.default_rng(1), 4, 0.01, (0.02, 0.05), max_lipschitz=0.5)
    rng = np.random.default_rng(2)
    a = rng.uniform(-0.1, 0.1, (500, 3))
    b = a + rng.normal(0, 1e-3, a.shape)
    ratio = np.linalg.norm(f(a) - f(b), axis=1) / np.linalg.norm(a - b, axis=1)
    assert ratio.max() <= 0.5 + 1e-9  # the map p + D(p) is injective
    assert np.abs(f(a)).max() > 1e-3


def test_obj_round_trip_and_variants(tmp_path):
    m = icosphere(2)
    (tmp_path / "s.obj").write_text(obj_text(m))
    r = read_obj(tmp_path / "s.obj")
    np.testing.assert_allclose(r.vertices, m.vertices, atol=1e-6)
    np.testing.assert_array_equal(r.faces, m.faces)
    (tmp_path / "q.obj").write_text("o quad\nv 0 0 0\nv 1 0 0\nv 1 1 0\nv 0 1 0 0.5 0.5 0.5\n"
                                    "vt 0 0\nf 1/1 2/2 3/3 4/4\nf -4 -3 -2\n")
    q = read_mesh(tmp_path / "q.obj")
    assert q.faces.tolist() == [[0, 1, 2], [0, 2, 3], [0, 1, 2]]
    (tmp_path / "bad.obj").write_text("v 0 0 zero\n")
    with pytest.raises(MeshError, match=r"bad\.obj"):
        read_mesh(tmp_path / "bad.obj")
    with pytest.raises(MeshError, match=r"mesh\.stl.*unsupported"):
        (tmp_path / "mesh.stl").write_text("solid")
        read_mesh(tmp_path / "mesh.stl")
    with pytest.raises(MeshError, match=r"nope\.ply.*not found"):
        read_mesh(tmp_path / "nope.ply")
    (tmp_path / "bad.ply").write_text("not a ply")
    with pytest.raises(MeshError, match=r"bad\.ply.*PLY"):
        read_mesh(tmp_path / "bad.ply")
