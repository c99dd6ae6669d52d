"""The command line: diagram pictures, simulate's outputs and its one-line errors."""

import subprocess
import sys

import pytest

from lapclip.diagrams.cli import main


def test_diagram_svg_draws_the_station(tmp_path):
    out = tmp_path / "station.svg"
    assert main(["diagram", "--svg", str(out), "--station-only"]) == 0
    svg = out.read_text()
    assert svg.lstrip().startswith("<?xml") or "<svg" in svg
    assert "panda.position" in svg and "camera.point_cloud" in svg


def test_diagram_svg_draws_the_whole_procedure(tmp_path):
    out = tmp_path / "all.svg"
    assert main(["diagram", "--svg", str(out), "--set", "{segmenter: {use_ground_truth: true}}"]) == 0
    svg = out.read_text()
    for name in ("operator_gate", "rcm_controller", "spline_localizer", "segmenter", "point_cloud_source"):
        assert name in svg


@pytest.mark.parametrize("argv, message", [
    (["simulate", "--scenario", "Nope", "--out", "{tmp}/x"], "unknown scenario 'Nope'"),
    (["simulate", "--out", "/proc/lapclip_cannot_write_here"], "cannot write to --out"),
    (["simulate", "--phantom", "{tmp}/missing", "--out", "{tmp}/y"], "no phantom.json"),
    (["simulate", "--set", "{phantom: [", "--out", "{tmp}/z"], "bad scenario override"),
])
def test_simulate_user_mistakes_are_one_line(argv, message, tmp_path):
    argv = [a.replace("{tmp}", str(tmp_path)) for a in argv]
    proc = subprocess.run([sys.executable, "-m", "lapclip.diagrams.cli", *argv], capture_output=True,
                          text=True, timeout=120)
    assert proc.returncode == 1
    assert message in proc.stderr
    assert proc.stderr.strip().count("\n") == 0, proc.stderr
    assert "Traceback" not in proc.stderr
