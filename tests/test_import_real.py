"""lapclip import-real: a cloud the test writes (PLY, mm) with CloudCompare-style segment files."""

import argparse

import numpy as np
import open3d as o3d
import pytest

from lapclip.diagrams.cli.import_real import add_import_real_arguments, run_import_real
from lapclip.diagrams.experiments.import_real import (
    RealImportError,
    import_real,
    match_segment,
)
from lapclip.systems.pointcloud.samples import Dataset

CENTRE = np.array([-0.198, -0.093, 1.355])  # the reference crop centre, camera frame, m


def _write(path, pts):
    o3d.io.write_point_cloud(str(path), o3d.geometry.PointCloud(o3d.utility.Vector3dVector(pts)))


def _recording(seed=0):
    """A table (plane 3 cm behind the centre) and a bumpy organ 2-4 cm in front of it with two
    'vessel' strips on it, in the camera frame (m); the strips as index sets."""
    rng = np.random.default_rng(seed)
    g = np.arange(-0.06, 0.06, 0.001)
    xx, yy = np.meshgrid(g, g)
    organ = np.column_stack([xx.ravel(), yy.ravel(), -0.01 + 0.005 * np.sin(30 * xx.ravel())]) + CENTRE
    t = np.arange(-0.2, 0.2, 0.002)
    tx, ty = np.meshgrid(t, t)
    table = np.column_stack([tx.ravel(), ty.ravel(), np.full(tx.size, 0.03)]) + CENTRE
    table = table[(np.abs(tx.ravel()) > 0.065) | (np.abs(ty.ravel()) > 0.065)]
    pts = np.vstack([organ, table])
    pts += rng.normal(0, 5e-5, pts.shape)
    duct = np.flatnonzero((np.abs(yy.ravel() - 0.02) < 0.002) & (np.abs(xx.ravel()) < 0.03))
    artery = np.flatnonzero((np.abs(yy.ravel() + 0.02) < 0.002) & (np.abs(xx.ravel()) < 0.03))
    return pts, duct, artery


@pytest.fixture
def dirs(tmp_path):
    clouds, labels = tmp_path / "clouds", tmp_path / "labels"
    clouds.mkdir()
    labels.mkdir()
    return clouds, labels, tmp_path / "out"


def test_round_trip_in_millimetres(dirs):
    clouds, labels, out = dirs
    pts, duct, artery = _recording()
    rng = np.random.default_rng(1)
    _write(clouds / "rec01.ply", pts * 1000.0)
    # segments as another tool exports them: re-ordered and not bit-identical (1e-4 mm off)
    _write(labels / "rec01_target1.ply", (pts[rng.permutation(duct)] * 1000.0) + 1e-4)
    _write(labels / "rec01_target2.ply", (pts[artery] * 1000.0) - 1e-4)
    _write(clouds / "rec02.ply", pts * 1000.0)                  # no labels: all background
    m = import_real(clouds, labels, out)
    assert m["count"] == 2 and m["recordings"][0]["units"] == "mm"
    assert m["recordings"][0]["target1"]["matched_fraction"] == 1.0
    ds = Dataset(out)
    d = ds[0]
    assert d["kind"] == "real" and set(np.unique(d["labels"])) == {0, 1, 2}
    # points came back in metres, in the camera frame
    assert np.allclose(d["points"].mean(axis=0), CENTRE + [0, 0, -0.01], atol=0.01)
    assert np.all(d["points"][:, 2] < CENTRE[2] + 0.02)            # the table was removed
    for lab, idx in ((1, duct), (2, artery)):
        sel = d["points"][d["labels"] == lab]
        ref = pts[idx]
        assert len(sel) > 10
        assert np.all(np.abs(sel[:, 1] - ref[:, 1].mean()) < 0.004)   # the strip, after 3 mm voxels
        assert np.ptp(sel[:, 0]) > 0.05
    assert set(np.unique(ds[1]["labels"])) == {0}


def test_metres_and_tolerance(dirs):
    clouds, labels, out = dirs
    pts, duct, _ = _recording()
    _write(clouds / "a.pcd", pts)
    _write(labels / "a_target1.ply", pts[duct] + 0.002)             # 2 mm off: outside 0.5 mm
    with pytest.raises(RealImportError, match="a_target1.ply"):
        import_real(clouds, labels, out)
    assert not out.exists() or not list(out.glob("sample_*"))
    m = import_real(clouds, labels, out, tolerance=0.004)
    assert m["recordings"][0]["units"] == "m" and m["count"] == 1
    idx, frac = match_segment(pts, pts[duct] + 0.002, 0.0005)
    assert len(idx) == 0 and frac == 0.0


def test_bad_inputs_name_the_file(dirs, capsys):
    clouds, labels, out = dirs
    pts, _, _ = _recording()
    bad = pts.copy()
    bad[5] = np.nan
    _write(clouds / "good.ply", pts)
    _write(clouds / "nan.ply", bad)
    parser = argparse.ArgumentParser()
    add_import_real_arguments(parser)
    args = parser.parse_args(["--clouds", str(clouds), "--labels", str(labels), "--out", str(out)])
    assert run_import_real(args) == 1
    err = capsys.readouterr().err.strip()
    assert "nan.ply" in err and "NaN" in err and "\n" not in err
    assert not out.exists() or not list(out.glob("sample_*"))      # nothing half-written
    (clouds / "nan.ply").unlink()
    (clouds / "empty.ply").write_text("ply\nformat ascii 1.0\nelement vertex 0\nproperty float x\n"
                                      "property float y\nproperty float z\nend_header\n")
    assert run_import_real(args) == 1
    assert "empty.ply" in capsys.readouterr().err
    (clouds / "empty.ply").unlink()
    blocker = out.parent / "blocker"
    blocker.write_text("x")
    args = parser.parse_args(["--clouds", str(clouds), "--labels", str(labels),
                              "--out", str(blocker / "out")])
    assert run_import_real(args) == 1
    assert "blocker" in capsys.readouterr().err
    args = parser.parse_args(["--clouds", str(out / "none"), "--labels", str(labels), "--out", str(out)])
    assert run_import_real(args) == 1
    assert "does not exist" in capsys.readouterr().err


def test_stray_label_files_and_an_existing_dataset_are_refused(dirs, capsys):
    clouds, labels, out = dirs
    pts, duct, artery = _recording()
    _write(clouds / "a.ply", pts)
    _write(labels / "a_duct.ply", pts[duct])                        # not a target name: refused
    with pytest.raises(RealImportError, match="a_duct.ply matches no recording's target name"):
        import_real(clouds, labels, out)
    (labels / "a_duct.ply").unlink()
    m = import_real(clouds, labels, out)                            # no target files: a warning
    assert m["count"] == 1 and "no target points" in capsys.readouterr().err
    _write(labels / "a_target1.ply", pts[duct])
    with pytest.raises(RealImportError, match="already holds a dataset"):
        import_real(clouds, labels, out)                            # never into an existing dataset


def test_evaluate_refuses_a_folder_that_mixes_datasets(tmp_path):
    from lapclip.diagrams.experiments.evaluate import evaluate_dataset
    from lapclip.systems.pointcloud.samples import make_sample, write_sample

    pts = np.random.default_rng(0).normal(size=(100, 3)).astype(np.float32)
    write_sample(tmp_path / "sample_000000.npz", make_sample(pts, np.zeros(100, np.uint8), np.eye(4), [0] * 6,
                                                             "real", -1))
    write_sample(tmp_path / "sample_000001.npz", make_sample(pts, np.zeros(100, np.uint8), np.eye(4), [0] * 6,
                                                             "phantom", 5))
    from lapclip.systems.segmenter.segmenter import OracleSegmenter

    with pytest.raises(ValueError, match="mixes datasets"):
        evaluate_dataset(tmp_path, segmenter=OracleSegmenter(), spline_metrics=False)
