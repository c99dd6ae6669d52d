"""Runs that never lie: every scenario builds and runs, true statuses and notes in the report,
exit codes, SIGTERM, --out, scenario errors that name the field, a phantom out of view."""

import json
import os
import signal
import subprocess
import sys
import time

import pytest

from lapclip.diagrams.cli.exitcodes import (
    EXIT_COMPLETED_WITH_FAILURES,
    EXIT_NOT_COMPLETED,
    EXIT_OK,
    procedure_exit_code,
)
from lapclip.diagrams.scenario import LoadScenario, ScenarioError, ScenarioNames
from lapclip.systems.operator.operators import Decision, ScriptedOperator


@pytest.mark.parametrize("name", ScenarioNames())
def test_every_scenario_builds_and_runs_briefly(name):
    """As Drake's hardware_sim does: a broken scenario fails CI here, not in a user's hands."""
    from pydrake.lcm import DrakeLcm
    from pydrake.systems.analysis import Simulator

    from lapclip.diagrams.procedure import MakeClipPositioningDiagram, RunProcedure

    scenario = LoadScenario(scenario_name=name, data="{simulation_duration: 0.3}")
    if scenario.station == "hardware":
        built = MakeClipPositioningDiagram(scenario, hardware=True, lcm=DrakeLcm("memq://"))
        sim = Simulator(built.diagram)
        sim.Initialize()
        sim.AdvanceTo(0.05)       # no robot status: the controller holds, nothing raises
        return
    report = RunProcedure(scenario, quiet=True)
    assert report["status"] == "timeout"                     # 0.3 s is not enough for a clip
    assert report["clips"] and all("not finished" in c["note"] for c in report["clips"])


class _Aborting(ScriptedOperator):
    def review_target(self, target, localization):
        return Decision("abort", note="operator saw smoke")


class _Crashing(ScriptedOperator):
    def review_target(self, target, localization):
        raise RuntimeError("operator console lost")


@pytest.mark.parametrize("operator, status", [(_Aborting, "aborted"),
                                              (_Crashing, "fault: RuntimeError: operator console lost")])
def test_abort_and_fault_reach_the_report_and_the_exit_code(operator, status):
    from lapclip.diagrams.procedure import RunProcedure

    scenario = LoadScenario(scenario_name="OneClip", data="{simulation_duration: 20}")
    report = RunProcedure(scenario, quiet=True, operator=operator(scenario.operator))
    assert report["status"] == status
    assert report["sim_s"] < 19                              # the gate ended the run, not the clock
    assert procedure_exit_code(report["status"], report["success_count"], report["clip_count"]) == 2
    assert report["clips"][0]["note"] != "pending"


def test_exit_codes_of_a_procedure():
    assert procedure_exit_code("completed", 6, 6) == EXIT_OK
    assert procedure_exit_code("completed", 5, 6) == EXIT_COMPLETED_WITH_FAILURES
    assert procedure_exit_code("completed", 0, 0) == EXIT_COMPLETED_WITH_FAILURES
    for s in ("aborted", "interrupted", "timeout", "fault: x"):
        assert procedure_exit_code(s, 6, 6) == EXIT_NOT_COMPLETED


def test_adjusted_target_is_planned_without_a_crash():
    """OneOfEverything's adjustment (duct clip 2, -2 mm) goes through the localizer's move_target."""
    from pydrake.systems.analysis import Simulator

    from lapclip.diagrams.procedure import MakeClipPositioningDiagram

    scenario = LoadScenario(scenario_name="OneOfEverything",
                            data='{operator: {order: ["cystic_duct:2"], max_clips: 1}}')
    built = MakeClipPositioningDiagram(scenario)
    sim = Simulator(built.diagram)
    ctx = built.gate.GetMyContextFromRoot(sim.get_mutable_context())
    sim.Initialize()
    for _ in range(200):
        sim.AdvanceTo(sim.get_context().get_time() + 0.05)
        events = built.gate.GetOutputPort("events").Eval(ctx)
        if any(e.type == "plan" for e in events):
            break
    reviews = [e for e in events if e.type == "review_target" and e.action != "reacquire"]
    assert reviews[0].action == "adjust" and reviews[0].shift_m == pytest.approx(-0.002)
    assert reviews[1].action == "approve"
    assert any(e.type == "plan" for e in events)
    assert not any(e.type == "fault" for e in events)


def test_sigterm_is_handled_like_ctrl_c(tmp_path):
    out = tmp_path / "run"
    env = dict(os.environ, PYTHONUNBUFFERED="1")
    proc = subprocess.Popen([sys.executable, "-m", "lapclip.diagrams.cli", "simulate", "--scenario", "OneClip",
                             "--out", str(out)], stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True,
                            env=env)
    try:
        deadline = time.time() + 120
        while not (out / "log.mcap").exists() and time.time() < deadline:
            time.sleep(0.2)
        time.sleep(2.0)
        proc.send_signal(signal.SIGTERM)
        rc = proc.wait(timeout=60)
    finally:
        proc.kill()
    report = json.loads((out / "report.json").read_text())
    assert rc == EXIT_NOT_COMPLETED and report["status"] == "interrupted"
    from mcap.reader import make_reader
    with open(out / "log.mcap", "rb") as f:
        assert make_reader(f).get_summary() is not None     # closed properly: indexed


def test_out_refuses_an_earlier_run_unless_overwrite(tmp_path):
    from lapclip.diagrams.cli.simulate import OutDirError, prepare_out_dir, writable_dir

    prepare_out_dir(tmp_path)                                # an earlier run: its manifest lists report.json
    (tmp_path / "report.json").write_text("{}")
    writable_dir(tmp_path)                                   # a single-file output (bench JSON) may share it
    (tmp_path / "phantom_3").mkdir()                         # a folder the run did not make
    with pytest.raises(OutDirError, match="--overwrite"):
        prepare_out_dir(tmp_path)
    prepare_out_dir(tmp_path, overwrite=True)
    assert not (tmp_path / "report.json").exists() and (tmp_path / "phantom_3").is_dir()
    prepare_out_dir(tmp_path / "new")                        # a new folder is fine


@pytest.mark.parametrize("data, message", [
    ("{simulation_duration: -5}", "simulation_duration must be a positive"),
    ("{phantom: {seed: x}}", "field 'phantom.seed': expected an integer, got 'x'"),
    ("{operator: {adjustments: [{shift_m: far}]}}", "field 'operator.adjustments[0].shift_m'"),
    ("{phantom: [", "at line 1, column"),
    ("{station: robot}", "station must be 'sim' or 'hardware'"),
])
def test_scenario_mistakes_name_the_field_or_position(data, message):
    with pytest.raises(ScenarioError, match=message.replace("[", r"\[").replace("(", r"\(")):
        LoadScenario(scenario_name="Sim", data=data)


def test_a_phantom_out_of_view_is_refused_before_the_run():
    from lapclip.diagrams.procedure import MakeClipPositioningDiagram

    scenario = LoadScenario(scenario_name="OneClip", data="{phantom: {position: [0.55, 2.0, 0.0]}}")
    with pytest.raises(ValueError, match="nothing of the phantom is in view"):
        MakeClipPositioningDiagram(scenario)


def test_simulate_refuses_a_hardware_scenario(capsys):
    from lapclip.diagrams.cli import main

    assert main(["simulate", "--scenario", "Hardware", "--out", "/nonexistent/never"]) == 1
    err = capsys.readouterr().err
    assert "lapclip run" in err and err.count("\n") == 1
