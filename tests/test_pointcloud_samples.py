"""Sample format: round trip, byte-identical files, atomic writes, 3-label view, clear errors."""

import numpy as np
import pytest

from lapclip.systems.pointcloud.samples import (
    Dataset,
    SampleError,
    load_sample,
    make_sample,
    sample_bytes,
    sample_index,
    sample_name,
    write_sample,
)


def _sample(kind="phantom", seed=4):
    rng = np.random.default_rng(seed)
    line = np.column_stack([np.linspace(0, 0.1, 11), np.zeros(11), np.full(11, 0.3)])
    return make_sample(rng.normal(size=(50, 3)), np.arange(50) % 7, np.eye(4), [480, 300, 1, 1, 2, 2],
                       kind, seed, phantom_seed=12,
                       centrelines_C={"cystic_duct": line, "cystic_artery": line + [0, 0.02, 0]},
                       target_centres_C={"cystic_duct": line[5], "cystic_artery": line[5]},
                       radii={"cystic_duct": 0.0025, "cystic_artery": 0.0025})


def test_round_trip_and_names(tmp_path):
    d = _sample()
    path = write_sample(tmp_path / sample_name(123), d)
    assert path.name == "sample_000123.npz" and sample_index(path) == 123
    e = load_sample(path)
    assert e["kind"] == "phantom" and e["seed"] == 4 and e["phantom_seed"] == 12
    assert e["points"].dtype == np.float32 and e["labels"].dtype == np.uint8
    assert np.array_equal(e["points"], d["points"]) and np.array_equal(e["labels"], d["labels"])
    assert e["centreline_cystic_artery"].shape == (11, 3) and e["radius_cystic_duct"] == 0.0025
    assert not list(tmp_path.glob(".*tmp*"))  # no temporary file left


def test_byte_identical():
    assert sample_bytes(_sample()) == sample_bytes(_sample())
    assert sample_bytes(_sample(seed=5)) != sample_bytes(_sample())


def test_dataset_three_label_view(tmp_path):
    write_sample(tmp_path / sample_name(0), _sample("phantom"))
    write_sample(tmp_path / sample_name(1), _sample("synthetic"))
    ds = Dataset(tmp_path)
    assert len(ds) == 2
    assert set(np.unique(ds[0]["labels"])) == {0, 1, 2}          # phantom: 3-label view
    assert set(np.unique(ds[1]["labels"])) == set(range(7))      # synthetic: 7 classes
    assert set(np.unique(Dataset(tmp_path, three_labels=False)[0]["labels"])) == set(range(7))
    assert set(np.unique(Dataset(tmp_path, three_labels=True)[1]["labels"])) == {0, 1, 2}


def test_errors_name_the_file(tmp_path):
    bad = tmp_path / "sample_000001.npz"
    bad.write_bytes(b"not a zip")
    with pytest.raises(SampleError, match="sample_000001.npz"):
        load_sample(bad)
    with pytest.raises(SampleError, match="NaN"):
        make_sample(np.full((3, 3), np.nan), np.zeros(3), np.eye(4), [1] * 6, "real", 0)
    with pytest.raises(SampleError, match="kind"):
        make_sample(np.zeros((3, 3)), np.zeros(3), np.eye(4), [1] * 6, "blender", 0)
    with pytest.raises(SampleError, match="does not exist"):
        Dataset(tmp_path / "missing")
    with pytest.raises(SampleError, match="cannot write"):
        write_sample(tmp_path / "no" / "such" / "sample_000002.npz", _sample())
