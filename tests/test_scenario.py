"""Scenario loading: named scenarios, YAML anchors, inline overrides, clear errors, the CLI."""

import subprocess
import sys

import pytest

from lapclip.diagrams.cli import main
from lapclip.diagrams.scenario import X_WR, DumpScenario, LoadScenario, Scenario, ScenarioError, ScenarioNames


def test_defaults_scenario_equals_dataclass_defaults():
    assert DumpScenario(LoadScenario(scenario_name="Defaults")) == DumpScenario(Scenario())


def test_one_of_everything_parses_every_field():
    s = LoadScenario(scenario_name="OneOfEverything")
    assert s.random_seed == 7 and s.phantom.kind == "synthetic" and s.phantom.seed == 3
    assert s.operator.order == ["cystic_artery:0", "cystic_duct:2"]
    assert s.operator.adjustments[0].shift_m == pytest.approx(-0.002)
    assert s.hardware.status_timeout_s == pytest.approx(0.05)
    # Anchored parts are inherited.
    assert s.trocar.position == [0.64, 0.0, 0.24]


def test_sim_and_hardware_share_the_bench():
    sim, hw = LoadScenario(scenario_name="Sim"), LoadScenario(scenario_name="Hardware")
    assert sim.trocar == hw.trocar and sim.camera.position == hw.camera.position
    assert hw.hardware.lcm_url.startswith("udpm://")
    assert {"Sim", "Hardware", "Defaults", "OneOfEverything"} <= set(ScenarioNames())
    assert not any(name.startswith("_") for name in ScenarioNames())


def test_inline_override_layers_on_top():
    s = LoadScenario(scenario_name="Sim", data="{phantom: {seed: 11}, operator: {max_clips: 2}}")
    assert s.phantom.seed == 11 and s.operator.max_clips == 2
    assert s.phantom.position == [0.55, 0.0, 0.0]  # the rest of the map is retained


def test_trocar_pose_points_down():
    R = X_WR(LoadScenario(scenario_name="Sim")).rotation().matrix()
    z = R[:, 2]
    assert z[2] < -0.95 and z[0] < 0  # down, tilted towards the phantom


@pytest.mark.parametrize("kwargs, message", [
    (dict(scenario_name="NoSuchScenario"), "unknown scenario 'NoSuchScenario'"),
    (dict(scenario_name="Sim", data="{phantom: {sede: 1}}"), "bad scenario override"),
    (dict(scenario_name="Sim", data="{robot: {q_home: [0, 0]}}"), "robot.q_home needs 7"),
    (dict(filename="does/not/exist.yaml", scenario_name="Sim"), "scenario file not found"),
])
def test_errors_are_one_clear_line(kwargs, message):
    with pytest.raises(ScenarioError, match=message) as info:
        LoadScenario(**kwargs)
    assert "\n" not in str(info.value)


def test_bad_yaml_file(tmp_path):
    bad = tmp_path / "bad.yaml"
    bad.write_text("Sim: {phantom: [unclosed\n")
    with pytest.raises(ScenarioError, match="bad YAML"):
        LoadScenario(filename=bad, scenario_name="Sim")


def test_cli_scenario_print_and_errors(capsys):
    assert main(["scenario", "--print", "Sim"]) == 0
    out = capsys.readouterr().out
    assert "trocar:" in out and "0.24" in out
    assert main(["scenario", "--print", "Nope"]) == 1
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and "unknown scenario 'Nope'" in err
    assert main(["frobnicate"]) == 1


def test_console_script_help_is_fast_and_lists_commands():
    out = subprocess.run([sys.executable, "-m", "lapclip.diagrams.cli", "--help"], capture_output=True,
                         text=True, timeout=60)
    assert out.returncode == 0
    for command in ("simulate", "generate", "train", "evaluate", "bench", "replay", "diagram"):
        assert command in out.stdout
