"""The phantom grammar: draws that differ in structure, valid geometry, cameras anywhere, valid samples."""

import numpy as np
import pytest

from lapclip.models.phantom.grammar import PROFILES, build_grammar_phantom, draw_view
from lapclip.models.phantom.grammar.cameras import DISTANCE_RANGE, MIN_ELEVATION_DEG
from lapclip.models.phantom.grammar.implicit import Ball, ImplicitField, star_mesh
from lapclip.models.phantom.mesh import check_mesh, points_inside
from lapclip.models.phantom.phantom import PhantomError
from lapclip.systems.geometry import arc_lengths
from lapclip.systems.pointcloud.config import PreprocessConfig
from lapclip.systems.pointcloud.samples import sample_bytes
from lapclip.systems.types import TARGET_ARTERY, TARGET_DUCT

SEEDS = range(10)


@pytest.fixture(scope="module")
def phantoms():
    return {s: build_grammar_phantom(s) for s in SEEDS}


def test_draws_differ_in_structure(phantoms):
    st = [p.info["structure"] for p in phantoms.values()]
    assert {s["convention"] for s in st} == {"anatomical", "swapped"}        # identity convention both ways
    assert {s["duct_side"] for s in st} == {1.0, -1.0}                        # the duct's side is no cue
    assert len({s["gallbladder_side"] for s in st}) >= 2
    assert len({s["liver"] for s in st}) >= 3
    assert {"free"} < {s["apex_tree"] for s in st}                            # joins a tube, or not
    assert len({s["body_tree"] for s in st}) >= 2
    assert len({s["items"]["supports"] for s in st}) >= 2
    diam = [d for s in st for d in s["diameters_mm"].values()]
    assert min(diam) < 3.0 and max(diam) > 5.0                                # tubes of any diameter
    # the duct is sometimes the thinner, sometimes the thicker tube
    thicker = {s["diameters_mm"]["cystic_duct"] > s["diameters_mm"]["cystic_artery"] for s in st}
    assert thicker == {True, False}


def test_structure_is_what_the_geometry_shows(phantoms):
    for p in phantoms.values():
        st = p.info["structure"]
        other = {m.name: m for m in p.meshes["other"]}
        apex = "cystic_duct" if st["convention"] == "anatomical" else "cystic_artery"
        body = "cystic_artery" if apex == "cystic_duct" else "cystic_duct"
        assert ("junction" in other) == (st["apex_tree"] != "free")
        if "junction" in other:   # the apex tube ends inside the junction tube
            assert points_inside(p.vessels[apex].centreline[-1:], other["junction"])[0]
        assert ("parent_vessel" in other) == (st["body_tree"] == "parent")
        assert ("side_branch" in other) == (st["body_tree"] == "branched")
        # the apex tube starts at the neck, nearer the gallbladder's tip than the body tube
        gb = p.meshes["gallbladder"][0]
        assert points_inside(np.stack([p.vessels[apex].centreline[0], p.vessels[body].centreline[0]]), gb).all()
        assert np.linalg.norm(p.vessels[apex].centreline[0, :2]) < 0.01
        if not st["parallel"]:   # diverging: the duct's far end on its drawn side
            assert np.sign(p.vessels["cystic_duct"].centreline[-1, 1]) == st["duct_side"]
        assert (len(p.meshes["liver"]) == 0) == (st["liver"] == "none")


def test_geometry_valid(phantoms):
    for p in phantoms.values():
        for key, m in p.meshes_flat():
            check_mesh(m, f"{key}/{m.name}", closed=True)
        for v in p.vessels.values():
            length = arc_lengths(v.centreline)[-1]
            assert 0.075 <= length <= 0.140
            assert np.min(v.centreline[:, 2]) - v.radius >= 0.003
            assert np.linalg.norm(p.target_centres[v.name] - v.centreline, axis=1).min() < 1e-3
        names = [m.name for m in p.meshes["other"]]
        assert len(names) == len(set(names))


def test_deterministic_per_seed(phantoms):
    again = build_grammar_phantom(3)
    for (ka, a), (kb, b) in zip(phantoms[3].meshes_flat(), again.meshes_flat()):
        assert ka == kb and np.array_equal(a.vertices, b.vertices) and np.array_equal(a.faces, b.faces)
    assert again.info == phantoms[3].info
    assert not np.array_equal(phantoms[3].vessels["cystic_duct"].centreline,
                              phantoms[4].vessels["cystic_duct"].centreline)
    with pytest.raises(PhantomError, match="seed"):
        build_grammar_phantom(-1)


def test_star_mesh_of_an_implicit_field_is_closed_and_contains_the_balls():
    rng = np.random.default_rng(0)
    balls = [Ball(np.array([0.0, 0.0, 0.0]), np.eye(3), np.array([0.03, 0.02, 0.01])),
             Ball(np.array([0.04, 0.01, 0.0]), np.eye(3), np.array([0.015, 0.015, 0.015]))]
    field = ImplicitField(balls, rng, noise=0.1)
    m = star_mesh(field, np.zeros(3), "blob", level=3)
    check_mesh(m, "blob", closed=True)
    assert points_inside(np.array([[0.0, 0.0, 0.0], [0.04, 0.01, 0.0]]), m).all()
    assert not points_inside(np.array([[0.1, 0.0, 0.0]]), m)[0]
    with pytest.raises(ValueError, match="outside"):
        star_mesh(field, np.array([0.2, 0.0, 0.0]), "blob")


def test_cameras_anywhere_on_the_hemisphere():
    rng = np.random.default_rng(1)
    centre = np.array([0.55, 0.0, 0.04])
    views = [draw_view(rng, centre) for _ in range(300)]
    d = np.array([v.distance for v in views])
    assert DISTANCE_RANGE[0] <= d.min() < 0.4 and 1.45 < d.max() <= DISTANCE_RANGE[1]
    assert {v.profile for v in views} == {p.name for p in PROFILES}
    el = np.degrees([v.elevation for v in views])
    assert el.min() >= MIN_ELEVATION_DEG and el.max() > 80.0
    rolls = np.array([v.roll for v in views])
    assert rolls.min() < -2.5 and rolls.max() > 2.5
    sigmas = [v.camera.noise.depth_sigma for v in views]
    assert max(sigmas) > 10 * min(sigmas)                     # the noise of several cameras
    for v in views[:50]:
        X = v.X_WC.GetAsMatrix4()
        to_centre = centre - X[:3, 3]
        assert abs(np.linalg.norm(to_centre) - v.distance) < 0.02
        assert to_centre @ X[:3, 2] / np.linalg.norm(to_centre) > 0.999   # C's +z looks at the centre
        assert X[2, 3] > centre[2]                                          # above the table


@pytest.fixture(scope="module")
def samples():
    from lapclip.diagrams.experiments.generate import SampleGenerator
    gen = SampleGenerator("phantom", family="grammar", phantoms=50)
    return gen, [gen.make(4, i) for i in range(3)]


def test_grammar_samples_are_valid(samples):
    _, ds = samples
    crop = PreprocessConfig()
    profiles = {(p.width, p.height) for p in PROFILES}
    for d in ds:
        assert d["kind"] == "phantom" and np.all(np.isfinite(d["points"])) and len(d["points"]) > 500
        assert {TARGET_DUCT, TARGET_ARTERY} <= set(np.unique(d["labels"]).tolist())
        for v in ("cystic_duct", "cystic_artery"):
            assert len(d[f"centreline_{v}"]) > 20 and np.all(np.isfinite(d[f"target_centre_{v}"]))
            assert 0.0009 - 1e-9 <= d[f"radius_{v}"] <= 0.0035 + 1e-9
        X = d["X_WC"]
        p_W = d["points"] @ X[:3, :3].T + X[:3, 3]
        assert np.all(p_W >= np.array(crop.crop_min) - 1e-4) and np.all(p_W <= np.array(crop.crop_max) + 1e-4)
        w, h = d["intrinsics"][:2]
        assert any(abs(w - pw * s) <= 1 and abs(h - ph * s) <= 1
                   for pw, ph in profiles for s in {p.render_scale for p in PROFILES})
    assert len({d["phantom_seed"] for d in ds}) == 3 and len({tuple(d["X_WC"].ravel()) for d in ds}) == 3


def test_grammar_sample_deterministic(samples):
    gen, ds = samples
    assert sample_bytes(gen.make(4, 1)) == sample_bytes(ds[1])


def test_generate_command_makes_a_grammar_dataset(tmp_path, capsys):
    import json

    from lapclip.diagrams.cli import main
    from lapclip.diagrams.experiments.generate import check_samples_match_manifest

    out = tmp_path / "g"
    assert main(["generate", "--kind", "phantom", "--family", "grammar", "--count", "2", "--seed", "6",
                 "--phantoms", "2", "--out", str(out), "--no-progress"]) == 0
    m = json.loads((out / "manifest.json").read_text())
    assert m["family"] == "grammar" and m["phantom_seeds"] == [6000, 6001] and m["phantoms"] == 2
    check_samples_match_manifest(out)          # what evaluate checks before reading a folder
    assert main(["generate", "--kind", "synthetic", "--family", "grammar", "--count", "1",
                 "--out", str(tmp_path / "x")]) == 1
    assert "--family is for --kind phantom only" in capsys.readouterr().err


@pytest.mark.slow
def test_two_workers_match_one_for_the_grammar(tmp_path):
    from lapclip.diagrams.experiments.generate import generate
    generate("phantom", 2, 8, tmp_path / "one", family="grammar", phantoms=2, progress=False)
    generate("phantom", 2, 8, tmp_path / "two", family="grammar", phantoms=2, workers=2, progress=False)
    for i in range(2):
        name = f"sample_{i:06d}.npz"
        assert (tmp_path / "one" / name).read_bytes() == (tmp_path / "two" / name).read_bytes()
