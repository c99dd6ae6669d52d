"""The tray and catenary families: their own recipes, deterministic, valid phantoms and samples."""

import numpy as np
import pytest

from lapclip.models.phantom.catenary import GENERATOR_VERSION as CATENARY_VERSION
from lapclip.models.phantom.catenary import build_catenary_phantom, catenary, superellipsoid
from lapclip.models.phantom.mesh import check_mesh, hidden_from, points_inside
from lapclip.models.phantom.phantom import PhantomError, load_phantom, write_phantom
from lapclip.models.phantom.tray import GENERATOR_VERSION as TRAY_VERSION
from lapclip.models.phantom.tray import build_tray_phantom
from lapclip.systems.geometry import arc_lengths
from lapclip.systems.types import TARGET_ARTERY, TARGET_DUCT

BUILDERS = {"tray": (build_tray_phantom, TRAY_VERSION), "catenary": (build_catenary_phantom, CATENARY_VERSION)}
BENCH_CAMERA_P = np.array([0.95, 0.25, 0.95])


@pytest.fixture(scope="module", params=sorted(BUILDERS))
def family(request):
    build, version = BUILDERS[request.param]
    return request.param, version, [build(s) for s in range(4)]


def test_family_phantoms_valid_and_deterministic(family):
    name, version, phantoms = family
    build = BUILDERS[name][0]
    again = build(2)
    for (ka, a), (kb, b) in zip(phantoms[2].meshes_flat(), again.meshes_flat()):
        assert ka == kb and np.array_equal(a.vertices, b.vertices)
    for p in phantoms:
        assert p.generator_version == version and p.info["family"] == name
        for key, m in p.meshes_flat():
            check_mesh(m, f"{key}/{m.name}", closed=True)
        gb = p.meshes["gallbladder"][0]
        for v in p.vessels.values():
            assert 0.080 <= arc_lengths(v.centreline)[-1] <= 0.145
            assert points_inside(v.centreline[:1], gb)[0]                      # starts inside the gallbladder
            s = arc_lengths(v.centreline)
            top = v.centreline[np.abs(s - 0.5 * s[-1]) <= 0.03] + [0.0, 0.0, v.radius + 2e-4]
            occluders = [m for k, m in p.meshes_flat() if k not in ("cystic_duct", "cystic_artery")
                         and not m.name.startswith(("ring", "clip"))]
            assert not hidden_from(top, occluders, BENCH_CAMERA_P)
    with pytest.raises(PhantomError):
        build(-3)


def test_family_conventions(family):
    name, _, phantoms = family
    names = {m.name for p in phantoms for m in p.meshes["other"]}
    for p in phantoms:
        duct, art = p.vessels["cystic_duct"], p.vessels["cystic_artery"]
        if name == "tray":     # the duct towards -y into a common bile duct on the floor; no ring, no grasper
            assert duct.centreline[-1, 1] < art.centreline[-1, 1] and duct.radius > art.radius
            assert "ring" not in p.bench and "grasper" not in p.bench
        else:                  # the artery from the neck's tip towards -y, thicker; the ring in view
            assert np.linalg.norm(art.centreline[0, :2]) < 1e-6 and art.radius > duct.radius
            assert art.centreline[-1, 1] < 0 < duct.centreline[-1, 1] and "ring" in p.bench
    assert ({"cbd", "tray_floor"} if name == "tray" else {"crossbar", "hook", "plate"}) <= names


def test_family_round_trips_the_phantom_format(family, tmp_path):
    _, _, phantoms = family
    write_phantom(phantoms[0], tmp_path / "ph")
    back = load_phantom(tmp_path / "ph")
    assert np.allclose(back.vessels["cystic_duct"].centreline, phantoms[0].vessels["cystic_duct"].centreline)


def test_superellipsoid_and_catenary_pieces():
    m = superellipsoid((0.03, 0.02, 0.01), 4.0, np.eye(3), np.zeros(3), "box", level=3)
    check_mesh(m, "box", closed=True)
    lo, hi = m.bounds()
    assert np.allclose(hi, [0.03, 0.02, 0.01], atol=2e-4) and np.allclose(lo, -hi, atol=2e-4)
    a, b = np.array([0.0, 0.0, 0.05]), np.array([0.1, 0.0, 0.05])
    line = catenary(np.random.default_rng(0), a, b, 0.01, 0.0)
    assert np.allclose(line[0], a) and np.allclose(line[-1], b)
    assert abs(line[:, 2].min() - 0.04) < 1e-3           # sags by 10 mm at the middle


@pytest.mark.parametrize("name", sorted(BUILDERS))
def test_family_generates_valid_samples(name, tmp_path):
    from lapclip.diagrams.experiments.generate import generate
    from lapclip.systems.pointcloud.samples import load_sample, sample_name
    m = generate("phantom", 1, 5, tmp_path / name, family=name, progress=False)
    assert m["family"] == name and m["samples_written"] == 1
    d = load_sample(tmp_path / name / sample_name(0))
    assert {TARGET_DUCT, TARGET_ARTERY} <= set(np.unique(d["labels"]).tolist())
    assert np.all(np.isfinite(d["points"])) and d["phantom_seed"] == 5000
