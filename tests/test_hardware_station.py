"""The hardware station on memq:// (in-process LCM, no network) against a fake drake-franka-driver."""

import time
from types import SimpleNamespace

import numpy as np
import pytest
from drake import lcmt_panda_command, lcmt_panda_status
from pydrake.lcm import DrakeLcm
from pydrake.systems.analysis import Simulator

from lapclip.diagrams.scenario import LoadScenario
from lapclip.diagrams.station import MakeStation, StationPortNames
from lapclip.models.robot import Q_HOME, PandaLimits
from lapclip.systems.hardware.panda_lcm import CommandGuard

CONTRACT = ["panda.position_measured", "panda.velocity_estimated", "panda.state_estimated",
            "panda.torque_external", "camera.point_cloud", "camera.X_WC"]


class FakeDriver:
    """Publishes PANDA_STATUS and records PANDA_COMMAND on the same DrakeLcm."""

    def __init__(self, lcm, q):
        self.lcm, self.q, self.commands = lcm, np.asarray(q, float), []
        lcm.Subscribe("PANDA_COMMAND", lambda data: self.commands.append(lcmt_panda_command.decode(data)))

    def publish_status(self):
        msg = lcmt_panda_status()
        msg.utime = int(time.time() * 1e6)
        msg.num_joints = 7
        msg.joint_position = list(self.q)
        for name in ("joint_position_desired", "joint_velocity", "joint_velocity_desired",
                     "joint_acceleration_desired", "joint_torque", "joint_torque_desired", "joint_torque_external"):
            setattr(msg, name, [0.0] * 7)
        msg.robot_mode = msg.kMove
        msg.control_mode = 1
        self.lcm.Publish("PANDA_STATUS", msg.encode())


def make(tmp_path=None):
    scenario = LoadScenario(scenario_name="Hardware", data="{hardware: {lcm_bus: default}}")
    lcm = DrakeLcm("memq://")
    station = MakeStation(scenario, hardware=True, lcm=lcm)
    return scenario, lcm, station


def test_same_port_names_as_the_simulated_station():
    _, _, station = make()
    inputs, outputs = StationPortNames(station)
    assert inputs == ["panda.position"]
    assert outputs[:len(CONTRACT)] == CONTRACT


def test_status_in_commands_out_with_wall_clock_stamps():
    scenario, lcm, station = make()
    driver = FakeDriver(lcm, Q_HOME)
    sim = Simulator(station)
    ctx = sim.get_mutable_context()
    q_cmd = Q_HOME + np.r_[0.01, np.zeros(6)]
    station.GetInputPort("panda.position").FixValue(ctx, q_cmd)
    driver.publish_status()
    sim.AdvanceTo(0.05)
    x = station.GetOutputPort("panda.state_estimated").Eval(ctx)
    np.testing.assert_allclose(x[:7], Q_HOME)
    lcm.HandleSubscriptions(0)
    assert driver.commands, "commands were published"
    first = next(c for c in driver.commands if c.num_joint_position == 7)
    np.testing.assert_allclose(first.joint_position, Q_HOME, atol=1e-12)  # first command = measured
    last = driver.commands[-1]
    assert abs(last.utime - time.time() * 1e6) < 5e6  # wall clock, not simulation time (which is ~0)
    assert last.control_mode_expected == 1
    # The step towards the command is rate limited: 0.01 rad needs several 1 ms steps at <= v_max dt.
    steps = np.diff([c.joint_position[0] for c in driver.commands if c.num_joint_position == 7])
    assert np.all(steps <= PandaLimits().v_max[0] * 1e-3 + 1e-12)


def test_stale_status_holds_the_last_command():
    scenario, lcm, station = make()
    driver = FakeDriver(lcm, Q_HOME)
    sim = Simulator(station)
    ctx = sim.get_mutable_context()
    station.GetInputPort("panda.position").FixValue(ctx, Q_HOME + 0.05)
    driver.publish_status()
    sim.AdvanceTo(0.01)
    time.sleep(scenario.hardware.contract.status_timeout_s + 0.05)  # no new status: stale
    sim.AdvanceTo(0.02)
    assert "stale" in station.GetOutputPort("panda.status").Eval(ctx)
    lcm.HandleSubscriptions(0)
    held = [c.joint_position[0] for c in driver.commands[-5:] if c.num_joint_position == 7]
    assert len(set(held)) == 1


def test_the_station_keeps_the_scenarios_contract_on_its_bus():
    """Channels from hardware.contract; without a DrakeLcm given, one on lcm_buses[hardware.lcm_bus]."""
    scenario = LoadScenario(scenario_name="Hardware", data=(
        "{hardware: {lcm_bus: default, contract: {status_channel: LAB_STATUS, command_channel: LAB_COMMAND}}}"))
    station = MakeStation(scenario, hardware=True)
    assert station.GetSubsystemByName("lcm").get_lcm_url() == "memq://"
    lcm = DrakeLcm("memq://")
    station = MakeStation(scenario, hardware=True, lcm=lcm)
    commands = []
    lcm.Subscribe("LAB_COMMAND", lambda data: commands.append(lcmt_panda_command.decode(data)))
    sim = Simulator(station)
    station.GetInputPort("panda.position").FixValue(sim.get_mutable_context(), Q_HOME)
    sim.AdvanceTo(0.01)
    lcm.HandleSubscriptions(0)
    assert len(commands) >= 10   # one per contract.command_period_s (1 ms) on the contract's channel
    assert "no PANDA_STATUS" in station.GetOutputPort("panda.status").Eval(sim.get_context())


def test_no_status_means_no_position_command():
    _, lcm, station = make()
    driver = FakeDriver(lcm, Q_HOME)
    sim = Simulator(station)
    station.GetInputPort("panda.position").FixValue(sim.get_mutable_context(), Q_HOME)
    sim.AdvanceTo(0.01)
    lcm.HandleSubscriptions(0)
    assert all(c.num_joint_position == 0 for c in driver.commands)
    assert "no PANDA_STATUS" in station.GetOutputPort("panda.status").Eval(sim.get_context())


def test_guard_clamps_position_velocity_and_acceleration():
    guard = CommandGuard(0.001)
    lim = PandaLimits()
    q0 = np.zeros(7)
    q, step, why = guard.guard(q0, np.zeros(7), np.full(7, 10.0), q0, "")
    assert "clamped" in why
    assert np.all(np.abs(step) <= lim.a_max * 1e-6 + 1e-15)  # from rest: acceleration-limited
    q, step, why = guard.guard(q0, np.zeros(7), np.full(7, np.nan), q0, "")
    assert "non-finite" in why and np.array_equal(q, q0)
    q, _, why = guard.guard(None, np.zeros(7), np.ones(7), np.full(7, 0.3), "")
    np.testing.assert_array_equal(q, np.full(7, 0.3))


def test_the_same_builder_makes_the_hardware_procedure():
    from lapclip.diagrams.procedure import MakeClipPositioningDiagram

    scenario = LoadScenario(scenario_name="Hardware", data="{hardware: {lcm_bus: default}}")
    built = MakeClipPositioningDiagram(scenario, hardware=True)
    names = {built.diagram.GetSubsystemByName(n).get_name() for n in
             ("station", "point_cloud_source", "segmenter", "spline_localizer", "operator_gate", "rcm_controller")}
    assert len(names) == 6
    with pytest.raises(ValueError, match="use_ground_truth needs the simulated station"):
        MakeClipPositioningDiagram(LoadScenario(scenario_name="Hardware", data=(
            "{hardware: {lcm_bus: default}, segmenter: {use_ground_truth: true}}")), hardware=True)


def test_lapclip_run_refuses_without_robot_status_and_sim_scenarios(tmp_path, capsys):
    from lapclip.diagrams.cli import main

    rc = main(["run", "--set", "{hardware: {lcm_bus: default}}", "--wait-status-s", "0.2",
               "--out", str(tmp_path / "r")])
    err = capsys.readouterr().err
    assert rc == 1 and "no PANDA_STATUS within 0.2 s" in err and err.count("\n") == 1
    assert main(["run", "--scenario", "OneClip", "--out", str(tmp_path / "s")]) == 1
    assert "use `lapclip simulate`" in capsys.readouterr().err


def test_lapclip_run_waits_for_status_then_runs_the_hardware_diagram(tmp_path):
    """With a status already published (memq delivers on the next handling) the run starts, holds when
    the status goes stale (no driver keeps publishing), and reports a timeout with a readable log."""
    import json

    from pydrake.lcm import DrakeLcm

    from lapclip.diagrams.cli.run import wait_for_status
    from lapclip.diagrams.procedure import RunProcedure

    scenario = LoadScenario(scenario_name="Hardware",
                            data="{hardware: {lcm_bus: default}, simulation_duration: 0.3}")
    import threading

    lcm = DrakeLcm("memq://")
    driver = FakeDriver(lcm, Q_HOME)
    threading.Timer(0.2, driver.publish_status).start()      # the driver comes up a moment later
    assert 0.1 < wait_for_status(lcm, "PANDA_STATUS", 2.0) < 2.0
    report = RunProcedure(scenario, out_dir=tmp_path, hardware=True, lcm=lcm, realtime_rate=1.0, quiet=True)
    assert report["status"] == "timeout" and report["sim_s"] == pytest.approx(0.3)
    assert json.loads((tmp_path / "report.json").read_text())["status"] == "timeout"
    from mcap.reader import make_reader
    with open(tmp_path / "log.mcap", "rb") as f:
        assert make_reader(f).get_summary() is not None


def test_zivid_camera_without_the_sdk_says_what_is_missing(monkeypatch):
    import sys

    from lapclip.systems.hardware.cameras import ZividCamera
    monkeypatch.setitem(sys.modules, "zivid", None)
    with pytest.raises(RuntimeError, match="pip install zivid"):
        ZividCamera()
    scenario = LoadScenario(scenario_name="Hardware", data="{hardware: {lcm_bus: default, camera: zivid}}")
    with pytest.raises(RuntimeError, match="Zivid SDK"):
        MakeStation(scenario, hardware=True, lcm=DrakeLcm("memq://"))


class _FakeZivid:
    """The part of the zivid API the camera system uses; a frame of 2 x 2 pixels in mm, one missing."""

    captures = 0

    class Settings:
        class Acquisition:
            pass

        def __init__(self, acquisitions):
            self.acquisitions = acquisitions

    class Application:
        def connect_camera(self, serial_number=None):
            return _FakeZivid.Camera()

    class Camera:
        def capture(self, settings):
            _FakeZivid.captures += 1
            xyz = np.array([[[0.0, 0.0, 1000.0], [10.0, 0.0, 1000.0]], [[np.nan] * 3, [0.0, 5.0, 1200.0]]])
            return SimpleNamespace(point_cloud=lambda: SimpleNamespace(copy_data=lambda kind: xyz))


def test_zivid_camera_captures_on_request_in_metres():
    from lapclip.systems.hardware.cameras import ZividCamera
    cam = ZividCamera(zivid_module=_FakeZivid)
    ctx = cam.CreateDefaultContext()
    cloud = cam.get_output_port().Eval(ctx)
    assert cloud.size() == 3                                   # the NaN pixel is dropped
    assert np.allclose(cloud.xyzs().T[1], [0.010, 0.0, 1.0])   # mm -> m
    cam.get_output_port().Eval(ctx)
    assert _FakeZivid.captures == 1                            # one capture per request (time), not per Eval
    ctx.SetTime(1.0)
    cam.get_output_port().Eval(ctx)
    assert _FakeZivid.captures == 2
