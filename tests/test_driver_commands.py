"""The robot-side driver's per-message logic alone (systems/hardware/franka_commands.py): the command
filter, the status message, the command player; and the `lapclip driver` command's one-line refusals.
No robot needed."""

import time
from types import SimpleNamespace

import numpy as np
import pytest
from drake import lcmt_panda_status
from franka_sim_bench import command
from pydrake.lcm import DrakeLcm

from lapclip.diagrams.cli import main
from lapclip.models.robot import Q_HOME, PandaLimits
from lapclip.systems.hardware.contract import LcmContract
from lapclip.systems.hardware.franka_commands import (
    REFLEX,
    CommandFilter,
    CommandPlayer,
    joint_range,
    status_message,
)
from lapclip.systems.hardware.franka_driver import DriverConfig, FrankaDriver


def test_filter_accepts_a_fresh_position_command():
    f = CommandFilter(LcmContract(model="panda", command_expiry_s=0.1))
    now = 1_700_000_000_000_000
    q, why = f.accept(command(Q_HOME, utime=now - 50_000), now)
    assert why == "ok" and np.allclose(q, Q_HOME)


@pytest.mark.parametrize("msg, reason", [
    (command(Q_HOME, utime=12_345_000), "expired"),                       # a simulation-time stamp (12 s)
    (command(Q_HOME, utime=1_700_000_000_000_000 - 200_000), "expired"),   # 0.2 s old
    (command(Q_HOME, utime=1_700_000_000_000_000 + 200_000), "expired"),   # from the future
    (command(Q_HOME, mode=2), "wrong control mode"),                        # velocity mode
    (command(Q_HOME[:6], n=6), "wrong size"),
    (command(np.r_[Q_HOME[:6], np.nan]), "not finite"),
    (command(np.r_[Q_HOME[:3], -0.01, Q_HOME[4:]]), "outside the joint range"),   # joint 4 above -0.0698
])
def test_filter_drops_what_drake_franka_driver_drops(msg, reason):
    now = 1_700_000_000_000_000
    if reason != "expired":
        msg.utime = now
    f = CommandFilter(LcmContract(model="panda", command_expiry_s=0.1))
    q, why = f.accept(msg, now)
    assert q is None and why == reason
    assert f.success_rate() == 0.0


def test_joint_ranges_of_the_two_models_differ_where_the_robots_do():
    lo_p, hi_p = joint_range("panda")
    lo_f, hi_f = joint_range("fr3")
    assert np.allclose(lo_p, PandaLimits().q_min + 0.01) and np.allclose(hi_p, PandaLimits().q_max - 0.01)
    assert lo_f[5] > 0.5 > lo_p[5]            # the FR3's joint 6 cannot go below 0.54 rad
    low_joint6 = command(np.r_[Q_HOME[:5], 0.2, Q_HOME[6]])
    assert CommandFilter(LcmContract(model="fr3")).accept(low_joint6, int(time.time() * 1e6))[0] is None
    assert CommandFilter(LcmContract(model="panda")).accept(low_joint6, int(time.time() * 1e6))[0] is not None
    with pytest.raises(ValueError):
        joint_range("ur5")


def test_status_message_carries_the_robot_state():
    st = SimpleNamespace(q=np.arange(7) * 0.1, dq=np.ones(7) * 0.01, q_d=np.zeros(7), dq_d=np.zeros(7),
                         ddq_d=np.zeros(7), tau_J=np.ones(7), tau_J_d=np.zeros(7), tau_ext_hat_filtered=np.ones(7) * 2,
                         robot_mode="reflex", time=12.5, control_command_success_rate=0.97)
    msg = lcmt_panda_status.decode(status_message(st, Q_HOME, 1_700_000_000_000_000).encode())
    assert msg.num_joints == 7 and np.allclose(msg.joint_position, st.q)
    assert np.allclose(msg.joint_position_desired, Q_HOME)           # the driver's target, not the robot's q_d
    assert msg.robot_mode == REFLEX == 4
    assert msg.robot_utime == 12_500_000 and msg.utime == 1_700_000_000_000_000
    assert msg.control_command_success_rate == pytest.approx(0.97)


def _played(pushes, dt, t_end):
    """The target franka-rs follows at each millisecond: the rows of the latest follow(), row i at i * dt."""
    out, j = [], 0
    for t in np.arange(pushes[0][0], t_end, dt):
        while j + 1 < len(pushes) and pushes[j + 1][0] <= t + 1e-9:
            j += 1
        t_push, rows = pushes[j]
        out.append(rows[min(int(round((t - t_push) / dt)), len(rows) - 1)])
    return np.asarray(out)


def _bursty_ramp(player, v, burst=14, n_bursts=80, stall=None, lengths=None):
    """The diagram's stream: one command per ms of its time, published `burst` at once every `burst` ms
    (`lengths`: one burst length per burst instead; `stall`: (burst number, seconds) without any command)."""
    pushes, t, k = [], 0.0, 0
    for b in range(n_bursts):
        if stall and b == stall[0]:
            t += stall[1]
        burst = burst if lengths is None else int(lengths[b])
        for j in range(burst):
            pushes.append((t + 1e-6 * j, player.push(np.full(7, v * 1e-3 * k), t + 1e-6 * j)))
            k += 1
        t += burst * 1e-3
    return pushes, t, v * 1e-3 * (k - 1)


def test_player_turns_a_bursty_stream_into_a_ramp():
    player = CommandPlayer(period_s=1e-3, delay_s=0.02)
    first = player.push(np.zeros(7), 0.0)
    assert first.shape == (1, 7) and not first.any()           # the first command: itself, held
    player = CommandPlayer(period_s=1e-3, delay_s=0.02)
    pushes, t_end, newest = _bursty_ramp(player, v=0.02)
    q = _played(pushes, 1e-3, t_end)[:, 3]
    v = np.diff(q) / 1e-3
    steady = v[300:]                                           # after the lag has built up
    assert np.all(np.abs(steady - 0.02) < 0.002), (steady.min(), steady.max())   # a ramp, not stairs
    # ... where the stairs of move_to() stood still for 13 ms of every 14 and jumped in one:
    stairs = np.diff(_played([(t, r[-1:]) for t, r in pushes], 1e-3, t_end)[:, 3]) / 1e-3
    assert np.sum(np.abs(stairs) < 1e-9) > 0.8 * len(stairs)
    assert q.max() <= newest + 1e-12                           # never past the newest command
    lag = newest - q[-1]
    assert 0 < lag < 0.02 * 0.03                               # behind by less than ~1.5 x the 20 ms delay
    # Irregular bursts (6-24 ms, as a loaded diagram publishes): the played velocity stays within 15 %.
    player = CommandPlayer(period_s=1e-3, delay_s=0.02)
    lengths = np.random.default_rng(0).integers(6, 25, 200)
    pushes, t_end, _ = _bursty_ramp(player, v=0.02, n_bursts=200, lengths=lengths)
    v = np.diff(_played(pushes, 1e-3, t_end)[:, 3]) / 1e-3
    assert np.all(np.abs(v[500:] - 0.02) < 0.003), (v[500:].min(), v[500:].max())


def test_player_holds_through_a_stall_and_resumes_without_a_jump():
    player = CommandPlayer(period_s=1e-3, delay_s=0.02)
    pushes, t_end, newest = _bursty_ramp(player, v=0.05, stall=(40, 0.3))
    q = _played(pushes, 1e-3, t_end)[:, 0]
    v = np.diff(q) / 1e-3
    assert np.all(v >= -1e-12)                                 # never backwards
    assert np.all(v <= 0.05 * 1.25 + 1e-9)                     # at most the player's top rate
    held = (v == 0.0)
    assert held.sum() > 250                                    # it held at the newest command during the stall
    assert abs(q[-1] - newest) < 0.05 * 0.03                   # and caught up with the lag afterwards


def test_player_refuses_bad_settings():
    for bad in ({"period_s": 0}, {"delay_s": -1}, {"min_rate": 1.2}, {"max_rate": 0.5}):
        with pytest.raises(ValueError):
            CommandPlayer(**bad)
    with pytest.raises(ValueError, match="feed"):
        FrankaDriver(DriverConfig(feed="fast"), DrakeLcm("memq://"))


def test_the_driver_config_checks_itself_and_its_contract():
    DriverConfig().validate()
    for config, message in ((DriverConfig(contract=LcmContract(command_channel="PANDA_STATUS")), "contract.command"),
                            (DriverConfig(contract=LcmContract(command_expiry_s=0.01)), "playback_delay_s"),
                            (DriverConfig(contract=LcmContract(control_mode="torque")), "contract.control_mode"),
                            (DriverConfig(backend="torque"), "backend")):
        with pytest.raises(ValueError, match=message):
            FrankaDriver(config, DrakeLcm("memq://"))


@pytest.mark.parametrize("flags, flag", [
    (["--fraction", "1.5"], "--fraction"),
    (["--expire-sec", "0"], "--expire-sec"),
    (["--playback-delay-s", "0.5"], "--playback-delay-s"),
    (["--status-channel", "PANDA_COMMAND"], "--command-channel"),
])
def test_cli_refuses_bad_settings_in_one_line(capsys, flags, flag):
    assert main(["driver", "franka", "--robot-ip", "127.0.0.1", *flags]) == 1
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and err[0].startswith(f"lapclip driver: error: {flag} ")


def test_cli_names_the_missing_extra(monkeypatch, capsys):
    import sys
    monkeypatch.setitem(sys.modules, "franka", None)   # as if franka-rs were not installed
    assert main(["driver", "franka", "--robot-ip", "127.0.0.1"]) == 1
    assert "pip install -e '.[franka]'" in capsys.readouterr().err


