"""Tests of the camera calibration from point pairs and `lapclip calibrate`."""

import json

import numpy as np
import pytest

from lapclip.diagrams.cli import main
from lapclip.systems.geometry import look_at_pose
from lapclip.systems.pointcloud.calibration import CalibrationError, fit_camera_pose, read_pairs
from lapclip.systems.pointcloud.camera import camera_pose
from lapclip.systems.pointcloud.config import CameraConfig

X_TRUE = look_at_pose([1.50, 0.25, 0.95], [0.60, 0.0, 0.04])


def _pairs(n=12, noise=0.0, seed=0):
    rng = np.random.default_rng(seed)
    p_W = np.c_[rng.uniform(0.45, 0.70, n), rng.uniform(-0.1, 0.1, n), rng.uniform(0.0, 0.08, n)]
    p_C = X_TRUE.inverse().multiply(p_W.T).T + rng.normal(0.0, noise, (n, 3))
    return p_C, p_W


def _write(path, p_C, p_W, header=True):
    lines = ["x_W,y_W,z_W,x_C,y_C,z_C,note"] if header else []
    for c, w in zip(p_C, p_W):
        lines.append(",".join(f"{v:.9f}" for v in (*w, *c)) + (",cone" if header else ""))
    if not header:  # headerless files hold the C columns first
        lines = [",".join(f"{v:.9f}" for v in (*c, *w)) for c, w in zip(p_C, p_W)]
    path.write_text("\n".join(lines) + "\n")
    return path


def test_exact_pairs_recover_the_pose():
    cal = fit_camera_pose(*_pairs())
    assert np.allclose(cal.X_WC.GetAsMatrix4(), X_TRUE.GetAsMatrix4(), atol=1e-9)
    assert cal.max_mm < 1e-6


def test_noisy_pairs_residuals_match_the_noise():
    cal = fit_camera_pose(*_pairs(n=40, noise=0.0003, seed=1))
    err = np.linalg.norm(cal.X_WC.translation() - X_TRUE.translation())
    assert err < 0.002  # 0.3 mm point noise, 40 pairs
    assert 0.3 < cal.rms_mm < 0.7  # ~sqrt(3) * 0.3 mm, less the fitted degrees of freedom


def test_snippet_reproduces_the_pose_through_camera_config():
    import yaml

    cal = fit_camera_pose(*_pairs())
    cam = yaml.safe_load(cal.camera_config_yaml())["camera"]
    X = camera_pose(CameraConfig(position=cam["position"], rpy_deg=cam["rpy_deg"]))
    assert np.allclose(X.GetAsMatrix4(), X_TRUE.GetAsMatrix4(), atol=1e-5)
    with pytest.raises(ValueError, match="rpy_deg"):
        camera_pose(CameraConfig(rpy_deg=[1.0, 2.0]))


def test_bad_pairs_are_one_line_errors():
    p_C, p_W = _pairs()
    with pytest.raises(CalibrationError, match="at least 3"):
        fit_camera_pose(p_C[:2], p_W[:2])
    bad = p_C.copy()
    bad[4, 1] = np.nan
    with pytest.raises(CalibrationError, match="pair 5 has a NaN"):
        fit_camera_pose(bad, p_W)
    line = np.linspace(0, 1, 6)[:, None] * [[0.1, 0.05, 0.0]]
    with pytest.raises(CalibrationError, match="collinear"):
        fit_camera_pose(line, line + [0.5, 0, 0])
    with pytest.raises(CalibrationError, match="equal shape"):
        fit_camera_pose(p_C, p_W[:5])


def test_reflection_is_not_returned():
    p_C, p_W = _pairs()
    cal = fit_camera_pose(p_C * [1, 1, -1], p_W)  # a mirrored camera set has no proper rotation fit
    assert np.isclose(np.linalg.det(cal.X_WC.rotation().matrix()), 1.0)
    assert cal.max_mm > 1.0


def test_read_pairs_with_and_without_header(tmp_path):
    p_C, p_W = _pairs()
    a = read_pairs(_write(tmp_path / "h.csv", p_C, p_W))
    b = read_pairs(_write(tmp_path / "n.csv", p_C, p_W, header=False))
    for got in (a, b):
        assert np.allclose(got[0], p_C, atol=1e-8) and np.allclose(got[1], p_W, atol=1e-8)
    (tmp_path / "bad.csv").write_text("x_C,y_C,z_C,x_W,y_W\n1,2,3,4,5\n")
    with pytest.raises(CalibrationError, match="lacks column"):
        read_pairs(tmp_path / "bad.csv")
    (tmp_path / "txt.csv").write_text("0,0,1,0.5,0,0\n0,a,1,0.5,0,0\n")
    with pytest.raises(CalibrationError, match=r"txt.csv:2: expected six numbers"):
        read_pairs(tmp_path / "txt.csv")
    with pytest.raises(CalibrationError, match="no such file"):
        read_pairs(tmp_path / "missing.csv")
    # Millimetres are refused, naming the line.
    with pytest.raises(CalibrationError, match=r"mm.csv:2: .*must be in metres"):
        read_pairs(_write(tmp_path / "mm.csv", p_C * 1000, p_W * 1000))


def test_cli(tmp_path, capsys):
    p_C, p_W = _pairs(noise=0.0001)
    f = _write(tmp_path / "pairs.csv", p_C, p_W)
    assert main(["calibrate", str(f), "--json", str(tmp_path / "cal.json")]) == 0
    out = capsys.readouterr().out
    assert "12 pairs: RMS residual" in out and "rpy_deg: [" in out
    doc = json.loads((tmp_path / "cal.json").read_text())
    assert doc["n_pairs"] == 12 and np.allclose(doc["X_WC"], X_TRUE.GetAsMatrix4(), atol=1e-3)
    p_W[3] += [0.01, 0, 0]  # one pair 10 mm off
    f = _write(tmp_path / "off.csv", p_C, p_W)
    refused = tmp_path / "refused.json"
    assert main(["calibrate", str(f), "--json", str(refused)]) == 1
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "RMS residual" in err[0]
    assert not refused.exists()  # a refused calibration writes nothing
    assert main(["calibrate", str(tmp_path / "none.csv")]) == 1
    assert "no such file" in capsys.readouterr().err
