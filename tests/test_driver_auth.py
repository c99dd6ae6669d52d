"""Who may move the arm (systems/hardware/command_auth.py, CommandFilter): the tag, the key file, the bus's
reach; the station signs, the driver refuses what is untagged, wrongly tagged, replayed or a jump; and,
against franka-sim on 127.0.0.1 with LCM on memq://, a foreign publisher moves nothing. No traffic leaves
this host: every bus here is memq:// (a udpm URL is only parsed, never opened)."""

import os
import time

import numpy as np
import pytest
from franka_sim_bench import Bench, command
from franka_sim_server import franka_sim  # noqa: F401 - the fixture

from lapclip.diagrams.cli import main
from lapclip.models.robot import Q_HOME
from lapclip.systems.hardware.command_auth import (
    bus_reach,
    key_or_refusal,
    leaves_host,
    load_key,
    sign,
    split,
    verify,
)
from lapclip.systems.hardware.contract import LcmContract
from lapclip.systems.hardware.franka_commands import CommandFilter, RefusalLog, driver_status

KEY = b"0123456789abcdef0123456789abcdef0123456789abcdef"
NOW = 1_700_000_000_000_000


@pytest.fixture
def key_file(tmp_path):
    p = tmp_path / "panda.key"
    p.write_bytes(KEY + b"\n")
    p.chmod(0o600)
    return p


@pytest.mark.parametrize("url, reach", [
    ("memq://", "process"),
    ("udpm://239.255.76.67:7667?ttl=0", "host"),
    ("udpm://239.255.76.67:7667", "host"),                  # LCM's default ttl is 0
    ("udpm://239.255.76.67:7667?ttl=1", "link"),
    ("udpm://239.255.76.67:7667?ttl=32", "network"),
    ("tcpq://127.0.0.1:7700", "host"),
    ("tcpq://192.168.1.5:7700", "network"),
])
def test_bus_reach(url, reach):
    assert bus_reach(url) == reach
    assert leaves_host(url) == (reach in ("link", "network"))


@pytest.mark.parametrize("url, message", [
    ("udpx://239.255.76.67:7667", "unknown provider"),
    ("udpm://239.255.76.67", "needs ADDRESS:PORT"),
    ("udpm://10.0.0.1:7667?ttl=0", "multicast group"),
    ("udpm://239.255.76.67:7667?ttl=300", "ttl must be an integer in 0-255"),
    ("udpm://239.255.76.67:7667?tll=1", "unknown option 'tll'"),
    ("bogus", "unknown provider"),
])
def test_a_bogus_lcm_url_is_refused_by_name(url, message):
    with pytest.raises(ValueError, match=message):
        bus_reach(url)


def test_key_file_must_be_long_private_and_present(tmp_path, key_file):
    assert load_key(key_file) == KEY
    short = tmp_path / "short.key"
    short.write_bytes(b"abc")
    short.chmod(0o600)
    with pytest.raises(ValueError, match="fewer than 32"):
        load_key(short)
    key_file.chmod(0o644)
    with pytest.raises(ValueError, match="readable by others"):
        load_key(key_file)
    with pytest.raises(ValueError, match="does not exist"):
        load_key(tmp_path / "none.key")


def test_a_bus_that_leaves_the_host_needs_a_key(key_file):
    assert key_or_refusal("memq://", "", "--key-file") is None
    assert key_or_refusal("udpm://239.255.76.67:7667?ttl=0", "", "--key-file") is None
    with pytest.raises(ValueError, match="can leave this host.*--key-file"):
        key_or_refusal("udpm://239.255.76.67:7667?ttl=1", "", "--key-file")
    assert key_or_refusal("udpm://239.255.76.67:7667?ttl=1", str(key_file), "--key-file") == KEY


def test_the_tag_covers_content_utime_and_channel():
    body = command(Q_HOME, utime=NOW).encode()
    wire = sign(KEY, "PANDA_COMMAND", body)
    got, tag = split(wire)
    assert got == body and verify(KEY, "PANDA_COMMAND", got, tag) == "ok"
    assert verify(KEY, "OTHER_COMMAND", got, tag) == "wrong tag"
    assert verify(b"x" * 32, "PANDA_COMMAND", got, tag) == "wrong tag"
    assert split(body) == (body, None) and verify(KEY, "PANDA_COMMAND", body, None) == "untagged"
    moved = command(Q_HOME + 0.01, utime=NOW).encode()        # same tag on other content
    assert verify(KEY, "PANDA_COMMAND", moved, tag) == "wrong tag"
    later = command(Q_HOME, utime=NOW + 1).encode()           # same content, another utime
    assert verify(KEY, "PANDA_COMMAND", later, tag) == "wrong tag"
    # LCM's decoder reads the message and ignores the trailer: drake-franka-driver's type still decodes.
    from drake import lcmt_panda_command
    assert lcmt_panda_command.decode(wire).utime == NOW


def test_filter_with_a_key_refuses_each_kind_and_counts_it():
    f = CommandFilter(LcmContract(model="panda"), key=KEY)
    q_meas = np.asarray(Q_HOME, float)

    def wire(q, utime, key=KEY):
        return sign(key, "PANDA_COMMAND", command(q, utime=utime).encode())

    assert f.accept_data(wire(Q_HOME, NOW), NOW, q_meas)[1] == "ok"
    assert f.accept_data(command(Q_HOME, utime=NOW + 1000).encode(), NOW + 1000, q_meas)[1] == "untagged"
    assert f.accept_data(wire(Q_HOME, NOW + 2000, key=b"y" * 32), NOW + 2000, q_meas)[1] == "wrong tag"
    assert f.accept_data(wire(Q_HOME, NOW), NOW + 3000, q_meas)[1] == "replayed"            # the same again
    assert f.accept_data(wire(Q_HOME, NOW - 500), NOW + 3000, q_meas)[1] == "replayed"      # an older one
    assert f.accept_data(wire(Q_HOME, NOW - 200_000), NOW + 3000, q_meas)[1] == "expired"
    jump = np.asarray(Q_HOME) + np.r_[0.3, np.zeros(6)]
    assert f.accept_data(wire(jump, NOW + 4000), NOW + 4000, q_meas)[1] == "jump"
    assert f.accept_data(b"\x00garbage" + b"LCT1" + b"z" * 32, NOW, q_meas)[1] == "wrong tag"
    q, why = f.accept_data(wire(np.asarray(Q_HOME) + 0.01, NOW + 5000), NOW + 5000, q_meas)
    assert why == "ok" and np.allclose(q, np.asarray(Q_HOME) + 0.01)
    assert f.refusals() == {"untagged": 1, "wrong tag": 2, "replayed": 2, "expired": 1, "jump": 1}
    status = __import__("json").loads(driver_status(f.counts, NOW, True))
    assert status["accepted"] == 2 and status["refused_total"] == 7 and status["tag_required"]


def test_filter_without_a_key_still_refuses_replays_and_jumps():
    f = CommandFilter(LcmContract(model="panda"))
    assert f.accept_data(command(Q_HOME, utime=NOW).encode(), NOW, Q_HOME)[1] == "ok"
    assert f.accept_data(command(Q_HOME, utime=NOW).encode(), NOW, Q_HOME)[1] == "replayed"
    far = np.asarray(Q_HOME) + np.r_[0, 0, 0, 0, 0, 0, 0.2]
    assert f.accept_data(command(far, utime=NOW + 1).encode(), NOW + 1, Q_HOME)[1] == "jump"
    assert f.accept_data(command(far, utime=NOW + 2).encode(), NOW + 2, np.full(7, np.nan))[1] == "jump"
    assert f.accept_data(b"not lcm", NOW, Q_HOME)[1] == "not a command"


def test_refusals_are_logged_once_then_counted_at_most_once_a_second():
    log = RefusalLog(period_s=1.0)
    assert "untagged" in log.note("untagged", 0.0)
    assert log.note("untagged", 0.1) is None and log.note("ok", 0.2) is None
    line = log.note("jump", 0.3)                      # a new reason: at once
    assert "jump: 1" in line and "untagged: 1" in line
    assert log.note("untagged", 0.5) is None
    assert "untagged: 2" in log.note("untagged", 1.4)            # both since the last line


def _station(key_file="", bus="default"):
    from pydrake.lcm import DrakeLcm

    from lapclip.diagrams.scenario import LoadScenario
    from lapclip.diagrams.station import MakeStation
    scenario = LoadScenario(scenario_name="Hardware", data=(
        f"{{hardware: {{lcm_bus: {bus}, contract: {{key_file: '{key_file}'}}}}}}"))
    lcm = DrakeLcm("memq://")
    return MakeStation(scenario, hardware=True, lcm=lcm), lcm


def test_the_station_tags_its_commands_with_the_scenarios_key(key_file):
    from pydrake.systems.analysis import Simulator
    station, lcm = _station(key_file)
    wires = []
    lcm.Subscribe("PANDA_COMMAND", wires.append)
    sim = Simulator(station)
    station.GetInputPort("panda.position").FixValue(sim.get_mutable_context(), Q_HOME)
    sim.AdvanceTo(0.005)
    lcm.HandleSubscriptions(0)
    assert len(wires) >= 4
    f = CommandFilter(LcmContract(), key=KEY, max_jump_rad=None)
    assert all(verify(KEY, "PANDA_COMMAND", *split(w)) == "ok" for w in wires)
    utimes = [f.accept_data(w, int(time.time() * 1e6))[1] for w in wires]
    assert set(utimes) <= {"ok", "wrong size"}         # (no status yet: the guard sends no position)


def test_the_station_refuses_a_bus_that_leaves_the_host_without_a_key():
    # (lcm= is memq://; the scenario's own franka bus, udpm ttl=0, is host-only and needs none)
    from pydrake.lcm import DrakeLcm

    from lapclip.diagrams.hardware import MakeHardwareStation
    from lapclip.diagrams.scenario import LoadScenario
    scenario = LoadScenario(scenario_name="Hardware")
    wide = LoadScenario(scenario_name="Hardware",
                        data="{lcm_buses: {franka: {lcm_url: 'udpm://239.255.76.67:7667?ttl=1'}}}")

    class Url:   # a DrakeLcm stand-in that says it is on the wide bus, without opening it
        def get_lcm_url(self):
            return wide.lcm_buses["franka"].lcm_url

    with pytest.raises(ValueError, match="can leave this host.*hardware.contract.key_file"):
        MakeHardwareStation(wide, lcm=Url())
    assert scenario.lcm_buses["franka"].lcm_url.endswith("ttl=0")
    assert MakeHardwareStation(scenario, lcm=DrakeLcm("memq://")) is not None


def test_the_driver_refuses_a_wide_bus_without_the_key_before_opening_it(capsys, key_file):
    rc = main(["driver", "franka", "--robot-ip", "127.0.0.1", "--lcm-url", "udpm://239.255.76.67:7667?ttl=1"])
    err = capsys.readouterr().err
    assert rc == 1 and "can leave this host" in err and "--key-file" in err and err.count("\n") == 1
    rc = main(["driver", "franka", "--robot-ip", "127.0.0.1", "--lcm-url", "udpq://x"])
    err = capsys.readouterr().err
    assert rc == 1 and err.startswith("lapclip driver: error: --lcm-url") and err.count("\n") == 1
    rc = main(["driver", "franka", "--robot-ip", "127.0.0.1", "--lcm-url", "memq://", "--expire-sec", "1e9"])
    assert rc == 1 and "--expire-sec" in capsys.readouterr().err
    key_file.chmod(0o640)
    rc = main(["driver", "franka", "--robot-ip", "127.0.0.1", "--lcm-url", "memq://", "--key-file", str(key_file)])
    assert rc == 1 and "chmod 600" in capsys.readouterr().err


def test_the_driver_says_who_can_command_it(key_file):
    from pydrake.lcm import DrakeLcm

    from lapclip.systems.hardware.franka_driver import DriverConfig, FrankaDriver
    lcm = DrakeLcm("memq://")
    open_driver = FrankaDriver(DriverConfig(lcm_url="memq://"), lcm)
    assert "any process on this host can command the arm" in open_driver.announce()
    keyed = FrankaDriver(DriverConfig(lcm_url="memq://", contract=LcmContract(key_file=str(key_file))), lcm)
    assert "valid tag" in keyed.announce() and "memq://" in keyed.announce()


@pytest.mark.slow
def test_a_foreign_publisher_moves_nothing_and_a_tagged_command_moves_the_arm(franka_sim, key_file):  # noqa: F811
    contract = LcmContract(model="fr3", key_file=str(key_file))
    bench = Bench.start_or_skip(franka_sim, start_at=tuple(Q_HOME), contract=contract)
    try:
        bench.pump_for(0.5)
        held = bench.q()
        far = held + np.r_[0.3, np.zeros(6)]

        def tagged(q, utime=None, key=KEY):
            return sign(key, "PANDA_COMMAND", command(q, utime=utime).encode())

        bench.pump_for(0.6, lambda t: command(far))                           # no tag
        bench.pump_for(0.6, lambda t: tagged(far, key=b"w" * 32))            # a wrong key
        bench.pump_for(0.6, lambda t: tagged(far))                            # tagged, but a 0.3 rad jump
        assert np.max(np.abs(bench.q() - held)) < 0.01
        counts = bench.driver.filter.counts
        assert counts["untagged"] > 50 and counts["wrong tag"] > 50 and counts["jump"] > 50
        assert counts["ok"] == 0
        # A genuine command captured off the bus and sent again (within the expiry window): replayed.
        sent = []
        bench.pump_for(0.05, lambda t: sent.append(tagged(held)) or sent[-1])
        bench.pump_for(0.06, lambda t: sent[-1])
        assert counts["replayed"] > 3
        assert np.max(np.abs(bench.q() - held)) < 0.01
        # The operator's station: tagged, fresh, a small smooth step; it moves.
        goal = held + np.r_[0.05, np.zeros(6)]
        bench.pump_for(2.0, lambda t: tagged(held + min(t / 1.0, 1.0) * (goal - held)))
        assert abs(bench.q()[0] - goal[0]) < 0.01 and counts["ok"] > 100
    except Exception:
        why = bench.starved(getattr(franka_sim, "trace", None))
        if why:
            pytest.skip(why)
        raise
    bench.close()
    assert os.environ.get("FRANKA_REALTIME") == "ignore"
