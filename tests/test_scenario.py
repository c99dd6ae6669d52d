"""Scenario loading: named scenarios, YAML anchors, inline overrides, Drake's own configs, clear errors, the
trocar's one home, the CLI."""

import subprocess
import sys

import numpy as np
import pytest

from lapclip.diagrams.cli import main
from lapclip.diagrams.scenario import (
    X_WR,
    DumpScenario,
    LoadScenario,
    Scenario,
    ScenarioError,
    ScenarioNames,
    TrocarConfig,
)


def test_defaults_scenario_equals_dataclass_defaults():
    assert DumpScenario(LoadScenario(scenario_name="Defaults")) == DumpScenario(Scenario())


def test_one_of_everything_parses_every_field():
    s = LoadScenario(scenario_name="OneOfEverything")
    assert s.random_seed == 7 and s.phantom.kind == "synthetic" and s.phantom.seed == 3
    assert s.operator.order == ["cystic_artery:0", "cystic_duct:2"]
    assert s.operator.adjustments[0].shift_m == pytest.approx(-0.002)
    assert s.hardware.contract.status_timeout_s == pytest.approx(0.05) and s.hardware.contract.model == "fr3"
    assert s.plant_config.time_step == pytest.approx(0.001)
    assert s.plant_config.discrete_contact_approximation == "lagged"
    assert s.simulator_config.integration_scheme == "runge_kutta3"
    assert s.lcm_buses["meldis"].lcm_url == "memq://null" and s.visualization.lcm_bus == "meldis"
    # Anchored parts are inherited.
    assert s.camera.render_scale == pytest.approx(0.5) and s.planner.retract_depth_m == pytest.approx(0.12)


def test_sim_and_hardware_share_the_bench():
    sim, hw = LoadScenario(scenario_name="Sim"), LoadScenario(scenario_name="Hardware")
    assert sim.trocar == hw.trocar and sim.camera.position == hw.camera.position
    # The hardware names its bus; the bus is Drake's DrakeLcmParams; the arm runs at the wall clock.
    assert hw.hardware.lcm_bus == "franka" and hw.lcm_buses["franka"].lcm_url.startswith("udpm://")
    assert hw.simulator_config.target_realtime_rate == 1.0 and sim.simulator_config.target_realtime_rate == 0.0
    assert sim.lcm_buses["default"].lcm_url == "memq://" and sim.hardware.lcm_bus == "default"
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


def test_the_trocar_has_one_home():
    """X_WR of the scenario's TrocarConfig is the one trocar pose: the Sim bench, the RCM bench and the
    station's trocar body all take it from there."""
    from lapclip.diagrams.experiments.bench_rcm import bench_trocar

    sim = X_WR(LoadScenario(scenario_name="Sim")).GetAsMatrix4()
    assert np.array_equal(sim, X_WR().GetAsMatrix4()) and np.array_equal(sim, X_WR(TrocarConfig()).GetAsMatrix4())
    assert np.array_equal(sim, bench_trocar().GetAsMatrix4())
    moved = LoadScenario(scenario_name="Sim", data="{trocar: {position: [0.6, 0.01, 0.25]}}")
    np.testing.assert_allclose(X_WR(moved).translation(), [0.6, 0.01, 0.25])


def test_the_lcm_contract_is_shared_by_station_and_driver():
    from lapclip.systems.hardware.contract import LcmContract
    from lapclip.systems.hardware.franka_driver import DriverConfig

    hw = LoadScenario(scenario_name="Hardware").hardware
    assert type(hw.contract) is LcmContract and hw.contract == DriverConfig().contract
    assert hw.contract.control_mode_bit == 1


@pytest.mark.parametrize("kwargs, message", [
    (dict(scenario_name="NoSuchScenario"), "unknown scenario 'NoSuchScenario'"),
    (dict(scenario_name="Sim", data="{phantom: {sede: 1}}"), "bad scenario override"),
    (dict(scenario_name="Sim", data="{robot: {q_home: [0, 0]}}"), "robot.q_home needs 7"),
    (dict(scenario_name="Sim", data="{hardware: {lcm_bus: lab}}"), "hardware.lcm_bus 'lab' is not one of lcm_buses"),
    (dict(scenario_name="Sim", data="{hardware: {contract: {model: ur5}}}"), "hardware.contract.model must be"),
    (dict(scenario_name="Sim", data="{hardware: {contract: {status_timeout_s: 0}}}"),
     "hardware.contract.status_timeout_s must be a positive"),
    (dict(scenario_name="Sim", data="{station: hardware}"), "simulator_config.target_realtime_rate must be 1.0"),
    (dict(scenario_name="Sim", data="{plant_config: {time_step: 0}}"), "plant_config.time_step must be positive"),
    (dict(scenario_name="Sim", data="{plant_config: {discrete_contact_approximation: soft}}"),
     "plant_config: Unknown discrete_contact_approximation: 'soft'"),
    (dict(scenario_name="Sim", data="{simulator_config: {integration_scheme: euler2}}"),
     "simulator_config: Unknown integration scheme"),
    (dict(scenario_name="Sim", data="{lcm_buses: {lab: {url: x}}}"), "unknown field 'lcm_buses.lab.url'"),
    (dict(scenario_name="Sim", data="{phantom: {position: 3}}"), "field 'phantom.position': expected a list"),
    (dict(scenario_name="Sim", data="{random_seed: 1.5}"), "field 'random_seed': expected an integer, got 1.5"),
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


def test_a_wrong_field_in_a_file_names_its_path_and_line(tmp_path):
    """Drake's loader names at most the last key; the message gives the whole path and the YAML line,
    also when the mistake sits in an anchored part."""
    bad = tmp_path / "mine.yaml"
    bad.write_text("_base: &base\n  phantom:\n    seed: three\n\nMine:\n  <<: *base\n  operator:\n"
                   "    adjustments:\n      - {vessel: cystic_duct, index: 2, shift_m: -0.002}\n"
                   "      - {vessel: cystic_duct, index: 1, shift: 0.001}\n")
    with pytest.raises(ScenarioError) as info:
        LoadScenario(filename=bad, scenario_name="Mine")
    assert str(info.value) == ("bad scenario Mine in mine.yaml: field 'phantom.seed' (line 3): expected an integer, "
                               "got 'three'")
    bad.write_text(bad.read_text().replace("seed: three", "seed: 3"))
    with pytest.raises(ScenarioError, match=r"unknown field 'operator.adjustments\[1\].shift' \(line 10\)"):
        LoadScenario(filename=bad, scenario_name="Mine")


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
