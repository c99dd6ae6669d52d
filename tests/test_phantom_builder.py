"""Tests of the procedural phantom builder, the phantom directory format and its loader."""

import json
import time

import numpy as np
import pytest

from lapclip.models.phantom.builder import build_phantom
from lapclip.models.phantom.config import PhantomBuilderConfig
from lapclip.models.phantom.mesh import TriMesh, check_mesh
from lapclip.models.phantom.mesh_io import write_obj
from lapclip.models.phantom.parts import clip_mesh
from lapclip.models.phantom.phantom import (
    MESH_KEYS,
    Phantom,
    PhantomError,
    Vessel,
    load_phantom,
    write_phantom,
)
from lapclip.systems.geometry import arc_lengths, point_at_arc_length, project_onto_polyline

SEEDS = range(8)


@pytest.fixture(scope="module")
def phantoms():
    return {(kind, s): build_phantom(s, kind) for kind in ("phantom", "synthetic") for s in SEEDS}


def _files(d):
    return {p.name: p.read_bytes() for p in sorted(d.iterdir()) if p.is_file()}


def test_same_seed_gives_byte_identical_directory(tmp_path):
    build_phantom(11, "synthetic", tmp_path / "a")
    build_phantom(11, "synthetic", tmp_path / "b")
    a, b = _files(tmp_path / "a"), _files(tmp_path / "b")
    assert "phantom.json" in a and any(n.endswith(".obj") for n in a)
    assert a == b
    build_phantom(12, "synthetic", tmp_path / "c")
    assert _files(tmp_path / "c")["phantom.json"] != a["phantom.json"]


def test_json_has_format_fields(tmp_path):
    build_phantom(4, "phantom", tmp_path)
    doc = json.loads((tmp_path / "phantom.json").read_text())
    assert doc["format"] == "lapclip-phantom/1"
    assert doc["seed"] == 4 and doc["kind"] == "phantom" and doc["generator_version"]
    assert set(doc["meshes"]) <= set(MESH_KEYS)
    for key in ("liver", "gallbladder", "cystic_duct", "cystic_artery"):
        assert doc["meshes"][key]
    for name in ("cystic_duct", "cystic_artery"):
        c = np.asarray(doc["vessels"][name]["centreline"])
        assert c.shape[1] == 3 and len(c) > 10
        assert len(doc["target_centres"][name]) == 3
    assert "ring.obj" in doc["meshes"]["other"] and doc["bench"]["ring"] == ["ring.obj"]


def test_vessel_diameters_per_kind(phantoms):
    synth = []
    for (kind, _), p in phantoms.items():
        for v in p.vessels.values():
            if kind == "phantom":
                assert v.radius == pytest.approx(0.0025)
            else:
                assert 0.001 <= v.radius <= 0.002
                synth.append(v.radius)
            # The tube mesh has the vessel's radius around its centreline.
            mesh = p.meshes[v.name][0]
            side = mesh.vertices[:-2]  # ring vertices (the last two are the cap centres)
            d = np.linalg.norm(side.reshape(len(v.centreline), -1, 3) - v.centreline[:, None], axis=-1)
            np.testing.assert_allclose(d, v.radius, atol=2e-6)
    assert np.ptp(synth) > 0.0005  # really drawn, not constant


def test_vessels_long_and_run_along_x(phantoms):
    for p in phantoms.values():
        for v in p.vessels.values():
            assert 0.08 <= v.length <= 0.125
            assert v.centreline[-1, 0] - v.centreline[0, 0] > 0.06  # general course +x of P
            assert np.all(np.diff(v.centreline[:, 0]) > 0)
            assert np.min(v.centreline[:, 2]) > v.radius  # above the table
            assert np.linalg.norm(v.centreline[0] - [0, 0, 0.05]) < 0.02  # leaves the neck


def test_duct_and_artery_keep_one_arrangement(phantoms):
    # The artery's far end lies on the -y side of the duct's in every phantom (config.duct_side = +1),
    # so the two 5 mm tubes can be told apart; duct_side = 0 restores the per-phantom coin.
    for p in phantoms.values():
        d, a = p.vessels["cystic_duct"].centreline, p.vessels["cystic_artery"].centreline
        assert d[-1, 1] > a[-1, 1] + 0.02
    coin = PhantomBuilderConfig(duct_side=0.0)
    sides = {np.sign(build_phantom(s, "phantom", config=coin).vessels["cystic_duct"].centreline[-1, 1])
             for s in SEEDS}
    assert sides == {-1.0, 1.0}


def test_target_regions_are_60mm_of_vessel(phantoms):
    for p in phantoms.values():
        for name, v in p.vessels.items():
            region = p.target_region(name)
            s_region = arc_lengths(region)[-1]
            assert 0.056 <= s_region <= 0.0601
            s = arc_lengths(v.centreline)
            np.testing.assert_allclose(p.target_arclength(name), 0.5 * s[-1], atol=1e-5)


def test_meshes_closed_outward_and_nondegenerate(phantoms):
    for p in list(phantoms.values())[:6]:
        for key, m in p.meshes_flat():
            check_mesh(m, m.name, closed=True)  # raises on open/inverted/degenerate meshes
            assert m.volume > 0
            if key in ("liver", "gallbladder", "fat"):
                out = np.einsum("ij,ij->i", m.vertex_normals, m.vertices - m.vertices.mean(axis=0))
                assert np.mean(out > 0) > 0.95


def _covered_from_above(points, mesh: TriMesh) -> np.ndarray:
    """Independent of the builder's ray caster: 2D point-in-triangle over triangles above each point."""
    tri = mesh.vertices[mesh.faces]
    a, b, c = tri[:, 0, :2], tri[:, 1, :2], tri[:, 2, :2]
    out = np.zeros(len(points), bool)
    for i, p in enumerate(points):
        def cross(u, v, w):
            return (v[:, 0] - u[:, 0]) * (w[:, 1] - u[:, 1]) - (v[:, 1] - u[:, 1]) * (w[:, 0] - u[:, 0])
        q = np.broadcast_to(p[:2], a.shape)
        d1, d2, d3 = cross(a, b, q), cross(b, c, q), cross(c, a, q)
        inside = ((d1 >= 0) & (d2 >= 0) & (d3 >= 0)) | ((d1 <= 0) & (d2 <= 0) & (d3 <= 0))
        out[i] = np.any(inside & (tri[:, :, 2].max(axis=1) > p[2]))
    return out


def test_no_target_region_hidden_under_fat(phantoms):
    n_fat = 0
    for p in phantoms.values():
        for name, v in p.vessels.items():
            top = p.target_region(name) + [0, 0, v.radius + 1e-4]
            for fat in p.meshes["fat"]:
                n_fat += 1
                assert not _covered_from_above(top, fat).any(), (p.seed, p.kind, name, fat.name)
    assert n_fat >= 2 * 2 * len(phantoms)


def test_round_trip_write_load(tmp_path, phantoms):
    p = phantoms[("synthetic", 5)]
    write_phantom(p, tmp_path)
    q = load_phantom(tmp_path)
    assert q.seed == p.seed and q.kind == p.kind and q.generator_version == p.generator_version
    assert [m.name for _, m in q.meshes_flat()] == [m.name for _, m in p.meshes_flat()]
    for (_, a), (_, b) in zip(p.meshes_flat(), q.meshes_flat()):
        np.testing.assert_array_equal(a.vertices, b.vertices)
        np.testing.assert_array_equal(a.faces, b.faces)
    for name in p.vessels:
        np.testing.assert_array_equal(p.vessels[name].centreline, q.vessels[name].centreline)
        assert p.vessels[name].radius == q.vessels[name].radius
        np.testing.assert_array_equal(p.target_centres[name], q.target_centres[name])
    def clips(ph):
        return [(c.vessel, c.fraction, c.mesh, c.X_PClip.tolist()) for c in ph.clips]
    assert clips(p) == clips(q)
    # Writing the loaded phantom again reproduces the files byte for byte.
    write_phantom(q, tmp_path / "again")
    assert _files(tmp_path / "again")["phantom.json"] == _files(tmp_path)["phantom.json"]


def _user_dir(tmp_path, p):
    d = tmp_path / "user"
    write_phantom(p, d)
    return d


def test_loader_missing_mesh_names_file(tmp_path, phantoms):
    d = _user_dir(tmp_path, phantoms[("phantom", 1)])
    (d / "duct.obj").unlink()
    with pytest.raises(PhantomError, match=r"duct\.obj.*not found"):
        load_phantom(d)


def test_loader_empty_mesh_names_file(tmp_path, phantoms):
    d = _user_dir(tmp_path, phantoms[("phantom", 1)])
    (d / "liver.obj").write_text("# nothing\n")
    with pytest.raises(PhantomError, match=r"liver\.obj.*empty"):
        load_phantom(d)


def test_loader_degenerate_mesh_names_file(tmp_path, phantoms):
    d = _user_dir(tmp_path, phantoms[("phantom", 1)])
    write_obj(TriMesh(np.array([[0, 0, 0], [1e-3, 0, 0], [2e-3, 0, 0]]), np.array([[0, 1, 2]]), "g"),
              d / "gallbladder.obj")
    with pytest.raises(PhantomError, match=r"gallbladder\.obj.*degenerate"):
        load_phantom(d)


def test_loader_mismatched_centreline_names_file(tmp_path, phantoms):
    d = _user_dir(tmp_path, phantoms[("phantom", 1)])
    doc = json.loads((d / "phantom.json").read_text())
    c = np.asarray(doc["vessels"]["cystic_artery"]["centreline"])
    doc["vessels"]["cystic_artery"]["centreline"] = (c * 1000.0).tolist()  # millimetres by mistake
    del doc["target_centres"]
    (d / "phantom.json").write_text(json.dumps(doc))
    with pytest.raises(PhantomError, match=r"artery\.obj.*outside"):
        load_phantom(d)


def test_loader_short_centreline_and_bad_json(tmp_path, phantoms):
    d = _user_dir(tmp_path, phantoms[("phantom", 1)])
    doc = json.loads((d / "phantom.json").read_text())
    good = json.dumps(doc)
    doc["vessels"]["cystic_duct"]["centreline"] = doc["vessels"]["cystic_duct"]["centreline"][:10]
    (d / "phantom.json").write_text(json.dumps(doc))
    with pytest.raises(PhantomError, match=r"phantom\.json.*cystic_duct.*mm long"):
        load_phantom(d)
    (d / "phantom.json").write_text(good.replace("lapclip-phantom/1", "other/2"))
    with pytest.raises(PhantomError, match=r"phantom\.json.*format"):
        load_phantom(d)
    (d / "phantom.json").write_text("{not json")
    with pytest.raises(PhantomError, match=r"phantom\.json.*JSON"):
        load_phantom(d)
    with pytest.raises(PhantomError, match="not found"):
        load_phantom(tmp_path / "nowhere")


def test_loader_reads_ply_and_defaults_target_centres(tmp_path, phantoms):
    p = phantoms[("synthetic", 2)]
    d = _user_dir(tmp_path, p)
    doc = json.loads((d / "phantom.json").read_text())
    m = p.meshes["cystic_duct"][0]
    # ASCII PLY for the duct, binary PLY for the artery.
    with open(d / "duct.ply", "w") as f:
        f.write(f"ply\nformat ascii 1.0\nelement vertex {len(m.vertices)}\nproperty float x\n"
                f"property float y\nproperty float z\nelement face {len(m.faces)}\n"
                "property list uchar int vertex_indices\nend_header\n")
        for v in m.vertices:
            f.write(f"{v[0]:.6f} {v[1]:.6f} {v[2]:.6f}\n")
        for t in m.faces:
            f.write(f"3 {t[0]} {t[1]} {t[2]}\n")
    a = p.meshes["cystic_artery"][0]
    header = (f"ply\nformat binary_little_endian 1.0\nelement vertex {len(a.vertices)}\nproperty double x\n"
              f"property double y\nproperty double z\nelement face {len(a.faces)}\n"
              "property list uchar int vertex_indices\nend_header\n").encode()
    faces = b"".join(np.uint8(3).tobytes() + t.astype("<i4").tobytes() for t in a.faces)
    (d / "artery.ply").write_bytes(header + a.vertices.astype("<f8").tobytes() + faces)
    doc["meshes"]["cystic_duct"] = ["duct.ply"]
    doc["meshes"]["cystic_artery"] = ["artery.ply"]
    shifted = {"cystic_artery": (np.asarray(doc["target_centres"]["cystic_artery"])).tolist()}
    doc["target_centres"] = {}
    for k in ("seed", "kind", "generator_version", "clips", "bench", "info"):
        doc.pop(k, None)
    (d / "phantom.json").write_text(json.dumps(doc))
    q = load_phantom(d)
    np.testing.assert_allclose(q.meshes["cystic_duct"][0].vertices, m.vertices, atol=1e-6)
    np.testing.assert_array_equal(q.meshes["cystic_artery"][0].vertices, a.vertices)
    np.testing.assert_array_equal(q.meshes["cystic_artery"][0].faces, a.faces)
    assert q.kind == "user" and q.seed is None
    np.testing.assert_allclose(q.target_centres["cystic_artery"], shifted["cystic_artery"], atol=1e-5)
    # A user-given target centre moves the target region.
    v = q.vessels["cystic_duct"]
    q2 = Phantom(q.meshes, q.vessels, {"cystic_duct": v.centreline[5]})
    assert q2.target_arclength("cystic_duct") == pytest.approx(arc_lengths(v.centreline)[5])


def test_in_target_region_uses_arc_length_not_distance():
    # A hairpin: the two legs are 10 mm apart, the middle is at the bend's far side.
    t = np.linspace(0, np.pi, 60)
    leg1 = np.stack([np.linspace(0.0, 0.05, 30), np.zeros(30), np.zeros(30)], 1)
    bend = np.stack([0.05 + 0.005 * np.sin(t), 0.005 - 0.005 * np.cos(t), np.zeros(60)], 1)
    leg2 = leg1[::-1] + [0, 0.01, 0]
    c = np.concatenate([leg1, bend[1:-1], leg2])
    v = Vessel("cystic_duct", c, 0.001)
    p = Phantom({}, {"cystic_duct": v})
    s = arc_lengths(v.centreline)
    mid = p.target_centres["cystic_duct"]
    assert abs(p.target_arclength("cystic_duct") - 0.5 * s[-1]) < 1e-9
    # Points on leg 1 at x = 0.01 and on leg 2 right next to it: far apart along the vessel.
    pts = np.array([[0.01, 0.0, 0.0005], [0.01, 0.01, 0.0005], [0.045, 0.0, 0.0], [mid[0], mid[1], 0.0008]])
    inside = p.in_target_region("cystic_duct", pts)
    s_pts = np.array([0.01, s[-1] - 0.01, 0.045, 0.5 * s[-1]])
    np.testing.assert_array_equal(inside, np.abs(s_pts - 0.5 * s[-1]) <= 0.03)
    assert inside.tolist() == [False, False, True, True]


def test_clip_mesh_dimensions():
    m = clip_mesh()
    check_mesh(m, "clip", closed=False)
    lo, hi = m.bounds()
    ext = hi - lo
    assert ext[0] == pytest.approx(0.0065)
    assert 0.008 <= ext[2] <= 0.011
    assert ext[1] < 0.003
    placed = [c for p in [build_phantom(s, "phantom", n_clips=3) for s in (0, 1)] for c in p.clips]
    assert len(placed) == 6


def test_bad_arguments_are_clear_errors():
    with pytest.raises(PhantomError, match="kind must be"):
        build_phantom(0, "cartoon")
    with pytest.raises(PhantomError, match="seed"):
        build_phantom(-1)
    with pytest.raises(PhantomError, match="n_clips"):
        build_phantom(0, n_clips=9)


def test_build_is_fast():
    build_phantom(100, "synthetic")
    t0 = time.perf_counter()
    for s in range(5):
        build_phantom(200 + s, "synthetic")
    per = (time.perf_counter() - t0) / 5
    assert per < 0.3, f"{per * 1e3:.0f} ms per phantom"


def test_add_bench_items_to_a_user_phantom(phantoms):
    from lapclip.models.phantom.builder import add_bench_items
    p = phantoms[("synthetic", 3)]
    bare = Phantom({k: v for k, v in p.meshes.items() if k != "other"}, p.vessels, dict(p.target_centres))
    q = add_bench_items(bare, seed=1, n_clips=4)
    names = [m.name for m in q.meshes["other"]]
    assert names == ["grasper", "ring", "clip", "clip_1", "clip_2", "clip_3"]
    assert set(q.bench) == {"ring", "grasper"} and "other" not in bare.meshes
    ring = q.meshes["other"][1]
    from lapclip.models.phantom.config import PhantomBuilderConfig
    np.testing.assert_allclose(ring.vertices.mean(axis=0), PhantomBuilderConfig().trocar_p_P, atol=1e-6)
    moved = add_bench_items(bare, config=PhantomBuilderConfig(trocar_p_P=[0.1, 0.02, 0.3]))
    np.testing.assert_allclose(moved.meshes["other"][1].vertices.mean(axis=0), [0.1, 0.02, 0.3], atol=1e-6)
    # The grasper's jaws reach the gallbladder near the duct's start.
    g = q.meshes["other"][0]
    gb = p.meshes["gallbladder"][0]
    d = np.min(np.linalg.norm(g.vertices[:, None] - gb.vertices[None, ::4], axis=-1))
    assert d < 0.006
    assert np.min(np.linalg.norm(g.vertices - p.vessels["cystic_duct"].centreline[0], axis=1)) < 0.03
    # Clips sit on the vessel at their fractions, duct first.
    assert [c.vessel for c in q.clips] == ["cystic_duct"] * 3 + ["cystic_artery"]
    for c in q.clips:
        v = q.vessels[c.vessel]
        expected = point_at_arc_length(v.centreline, c.fraction * v.length)
        np.testing.assert_allclose(c.X_PClip[:3, 3], expected, atol=1e-5)
        _, dist = project_onto_polyline(c.X_PClip[:3, 3][None], v.centreline)
        assert dist[0] < 1e-5
    # Items already there are not added twice.
    assert [m.name for m in add_bench_items(q).meshes["other"]] == names


def test_cli_writes_a_phantom_directory(tmp_path, capsys):
    from lapclip.diagrams.cli import main
    assert main(["phantom", "--seed", "5", "--kind", "synthetic", "--out", str(tmp_path / "p"), "--clips", "2"]) == 0
    q = load_phantom(tmp_path / "p")
    assert q.seed == 5 and q.kind == "synthetic" and len(q.clips) == 2
    assert "phantom.json" in capsys.readouterr().out
    assert main(["phantom", "--seed", "-1", "--out", str(tmp_path / "bad")]) == 1
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "seed" in err[0]
