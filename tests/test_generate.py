"""lapclip generate: determinism, labels that agree with the geometry, kinds, resume, shards, errors."""

import argparse
import json

import numpy as np
import pytest

from lapclip.diagrams.cli.generate import add_generate_arguments, run_generate
from lapclip.diagrams.experiments.generate import (
    PHANTOMS_PER_DATASET,
    SampleGenerator,
    bench_camera_pose,
    generate,
    parse_shard,
    phantom_camera,
)
from lapclip.systems.geometry import look_at_pose, project_onto_polyline
from lapclip.systems.pointcloud.samples import Dataset, load_sample, sample_name
from lapclip.systems.types import NUM_CLASSES, TARGET_ARTERY, TARGET_DUCT

VOXEL_SLACK = 0.003  # a voxel mean may sit up to about a voxel from its raw points


@pytest.fixture(scope="module")
def synthetic(tmp_path_factory):
    out = tmp_path_factory.mktemp("syn")
    manifest = generate("synthetic", 4, 11, out, progress=False)
    return out, manifest


def test_same_seed_byte_identical(synthetic, tmp_path):
    out, _ = synthetic
    generate("synthetic", 4, 11, tmp_path, shard=(2, 4), progress=False)   # only index 2
    assert [p.name for p in tmp_path.glob("sample_*.npz")] == [sample_name(2)]
    assert (tmp_path / sample_name(2)).read_bytes() == (out / sample_name(2)).read_bytes()
    other = generate("synthetic", 1, 12, tmp_path / "other", progress=False)
    assert other["samples_written"] == 1
    assert (tmp_path / "other" / sample_name(0)).read_bytes() != (out / sample_name(0)).read_bytes()


def test_synthetic_samples_have_every_class_and_sane_sizes(synthetic):
    out, manifest = synthetic
    ds = Dataset(out)
    assert len(ds) == 4 and manifest["samples"] == 4
    seen = np.zeros(NUM_CLASSES, bool)
    radii = []
    for d in ds:
        assert d["kind"] == "synthetic" and d["points"].dtype == np.float32
        assert 1000 < len(d["points"]) < 20000
        seen |= np.bincount(d["labels"], minlength=NUM_CLASSES) > 0
        radii += [d["radius_cystic_duct"], d["radius_cystic_artery"]]
        # close views at a quarter, bench-like views at half the Zivid resolution (wide recipe)
        assert (d["intrinsics"][0], d["intrinsics"][1]) in ((480, 300), (960, 600))
    assert seen.all()
    assert all(0.001 - 1e-9 <= r <= 0.003 + 1e-9 for r in radii)   # diameters U[2, 6] mm (wide recipe)
    assert sum(manifest["class_counts"].values()) == sum(len(d["points"]) for d in ds)


def test_target_labels_agree_with_the_geometry(synthetic):
    out, _ = synthetic
    spans = []
    for d in Dataset(out):
        for v, lab in (("cystic_duct", TARGET_DUCT), ("cystic_artery", TARGET_ARTERY)):
            line, centre, r = d[f"centreline_{v}"], d[f"target_centre_{v}"], d[f"radius_{v}"]
            sel = d["labels"] == lab
            if sel.sum() < 5:
                continue
            s, dist = project_onto_polyline(d["points"][sel], line)
            s_c, _ = project_onto_polyline(centre[None], line)
            assert np.all(np.abs(s - s_c[0]) <= 0.030 + VOXEL_SLACK)       # within 30 mm along it
            assert np.all(dist <= r + 0.0015 + VOXEL_SLACK)                # on the vessel
            spans.append(np.ptp(s))
            # vessel points outside the target region lie beyond 30 mm along the centreline
            other = d["labels"] == (5 if lab == TARGET_DUCT else 6)
            if other.any():
                s_o, dist_o = project_onto_polyline(d["points"][other], line)
                near = dist_o <= r
                assert np.all(np.abs(s_o[near] - s_c[0]) >= 0.030 - VOXEL_SLACK)
    assert len(spans) >= 4
    assert 0.045 < np.median(spans) <= 0.066   # target regions are about 60 mm of vessel


def test_resume_skips_complete_samples(synthetic):
    out, _ = synthetic
    m = generate("synthetic", 4, 11, out, progress=False)
    assert m["samples_written"] == 0 and m["samples_skipped"] == 4
    manifest = json.loads((out / "manifest.json").read_text())
    assert manifest["samples_skipped"] == 4 and manifest["seed"] == 11
    assert abs(sum(manifest["class_frequencies"].values()) - 1.0) < 1e-9


def test_phantom_kind_fixed_camera_and_5mm_vessels():
    gen = SampleGenerator("phantom")
    X_nominal = look_at_pose(phantom_camera().position, phantom_camera().look_at)
    seeds = set()
    for i in (0, 1):
        d = gen.make(3, i)
        assert d["kind"] == "phantom"
        assert d["radius_cystic_duct"] == pytest.approx(0.0025)
        assert d["radius_cystic_artery"] == pytest.approx(0.0025)
        X = d["X_WC"]
        assert np.linalg.norm(X[:3, 3] - X_nominal.translation()) <= 0.005 * np.sqrt(3) + 1e-9
        cos = (np.trace(X_nominal.rotation().matrix().T @ X[:3, :3]) - 1) / 2
        assert np.degrees(np.arccos(np.clip(cos, -1, 1))) < 1.0
        assert 2000 < len(d["points"]) < 12000
        assert {1, 2} <= set(np.unique(d["labels"]))
        seeds.add(d["phantom_seed"])
    assert seeds == {3000, 3001} and PHANTOMS_PER_DATASET == 12
    rng = np.random.default_rng(0)
    assert not np.allclose(bench_camera_pose(rng, phantom_camera()).GetAsMatrix4(),
                           X_nominal.GetAsMatrix4())


def test_phantoms_sets_how_many_distinct_phantoms_a_dataset_cycles_through():
    from lapclip.diagrams.experiments.generate import dataset_identity
    gen = SampleGenerator("phantom", phantoms=2)
    assert [gen.phantoms, gen.make(7, 4)["phantom_seed"]] == [2, 7000]      # 4 % 2
    # a dataset of another phantom count is another dataset (never mixed into one folder) ...
    a = dataset_identity("phantom", 7, None, "procedural", "procedural", "wide", 60)
    b = dataset_identity("phantom", 7, None, "procedural", "procedural", "wide")
    assert a["phantoms"] == 60 and a != b
    # ... while the default keeps the identity of folders made before the option existed
    assert "phantoms" not in b
    with pytest.raises(ValueError, match="--phantoms"):
        SampleGenerator("phantom", phantoms=0)


def test_cli_errors_are_one_line(tmp_path, capsys):
    parser = argparse.ArgumentParser()
    add_generate_arguments(parser)
    blocker = tmp_path / "file"
    blocker.write_text("x")
    args = parser.parse_args(["--kind", "synthetic", "--count", "1", "--out", str(blocker / "sub")])
    assert run_generate(args) == 1
    err = capsys.readouterr().err.strip()
    assert err.startswith("lapclip generate: error:") and "\n" not in err and "sub" in err
    args = parser.parse_args(["--kind", "synthetic", "--count", "1", "--out", str(tmp_path),
                              "--shard", "3/2"])
    assert run_generate(args) == 1
    assert "--shard" in capsys.readouterr().err
    assert parse_shard("1/4") == (1, 4)
    with pytest.raises(ValueError):
        parse_shard("x")
    args = parser.parse_args(["--kind", "synthetic", "--count", "1", "--out", str(tmp_path),
                              "--phantom", str(tmp_path)])
    assert run_generate(args) == 1
    assert not list(tmp_path.glob("sample_*"))


@pytest.mark.slow
def test_two_workers_match_one(synthetic, tmp_path):
    out, _ = synthetic
    generate("synthetic", 4, 11, tmp_path, workers=2, progress=False)
    for i in range(4):
        assert (tmp_path / sample_name(i)).read_bytes() == (out / sample_name(i)).read_bytes()
    assert load_sample(tmp_path / sample_name(0))["seed"] == load_sample(out / sample_name(0))["seed"]


def test_user_phantom_directory(tmp_path):
    from lapclip.models.phantom.builder import build_phantom
    from lapclip.models.phantom.phantom import write_phantom
    write_phantom(build_phantom(5, "phantom"), tmp_path / "ph")
    m = generate("phantom", 2, 0, tmp_path / "out", phantom_dir=tmp_path / "ph", progress=False)
    assert m["phantom_seeds"] == [5] and m["samples_written"] == 2
    a, b = (load_sample(tmp_path / "out" / sample_name(i)) for i in range(2))
    assert a["kind"] == b["kind"] == "phantom" and {1, 2} <= set(np.unique(a["labels"]))
    assert not np.array_equal(a["X_WC"], b["X_WC"])          # pose jitter differs per sample
