"""STOP in a whole simulated run (OneClip): pressed mid-motion by the scripted operator, the arm holds (from the
MCAP log at 1 kHz), nothing moves it until the retraction is approved, and the run ends with the clip stopped."""

import numpy as np
import pytest

from lapclip.diagrams.scenario import LoadScenario

# From the first control step after the press the command brakes to rest at the joints' acceleration limits
# (systems/rcm/brake.py: from about 0.19 rad/s, within 30 ms) and holds there. The simulated arm is the stand-in
# for the Panda's own joint position loop (stiff, with the command's acceleration fed forward), so it stops with
# the command: 50 ms after the press it moves at under 1 % of its speed at the press and under 2e-3 rad/s (the
# operator's station's goal: about zero), and it stays within 0.5 v^2 / a of where it was.
HOLD_SPEED = 1e-4
BRAKE_S = 0.03
HOLD_S = 1.0  # the scripted operator looks this long (sim time) before it answers "retract"


@pytest.fixture(scope="module")
def stopped_run(tmp_path_factory):
    from lapclip.diagrams.procedure import RunProcedure
    from lapclip.systems.operator.operators import ScriptedOperator

    out = tmp_path_factory.mktemp("stop")
    scenario = LoadScenario(scenario_name="OneClip", data="{segmenter: {use_ground_truth: true}, "
                                                          "logging: {joint_rate_hz: 1000.0, log_clouds: false}}")
    operator = ScriptedOperator(scenario.operator, stop_at_fraction=0.5, after_stop="retract",
                                after_stop_delay_s=HOLD_S)
    report = RunProcedure(scenario, out_dir=out, operator=operator, quiet=True)
    return out, report, operator


def _log(out):
    from lapclip.systems.logger.mcap_log import iter_log

    events, states, commands = [], [], []
    for msg in iter_log(out / "log.mcap", topics=["/operator/events", "/panda/joint_states", "/panda/command"]):
        if msg.topic == "/operator/events":
            events.append(msg.value)
        else:
            joints = msg.value.joints
            row = (msg.log_time_ns * 1e-9, np.array([j.position for j in joints]),
                   np.array([j.velocity for j in joints]))
            (states if msg.topic == "/panda/joint_states" else commands).append(row)
    return events, states, commands


@pytest.mark.slow
def test_stop_mid_motion_holds_the_arm_until_the_retraction_is_approved(stopped_run):
    out, report, operator = stopped_run
    events, states, commands = _log(out)
    types = [e["type"] for e in events]
    assert "stopped" in types and types.index("stopped") < types.index("after_stop") < types.index("plan_retract")
    stopped = events[types.index("stopped")]
    assert stopped["by"] == "scripted" and "jaws on the way to cystic_duct clip 0" in stopped["note"]
    t_press = stopped["t"]
    assert abs(t_press - operator.stop_pressed_at_s) < 0.011          # the gate saw it at its next update
    approve_retract = next(e["t"] for e in events if e["type"] == "approve" and e["plan_id"].startswith("retract"))
    assert approve_retract >= operator.stop_pressed_at_s + HOLD_S - 0.011

    t_pressed = operator.stop_pressed_at_s
    t = np.array([s[0] for s in states])
    speed = np.array([np.max(np.abs(s[2])) for s in states])
    q = np.array([s[1] for s in states])
    before = speed[(t > t_pressed - 0.005) & (t <= t_pressed)].max()
    assert before > 0.01                                               # it was moving when STOP came
    after_50ms = speed[(t >= t_pressed + 0.05) & (t < approve_retract)].max()
    assert after_50ms < min(0.01 * before, 2e-3), (after_50ms, before)
    held = (t >= t_pressed + 0.2) & (t < approve_retract)
    assert held.sum() > 150 and speed[held].max() < HOLD_SPEED, speed[held].max()
    i0 = np.searchsorted(t, t_pressed)
    assert np.max(np.abs(q[(t >= t_pressed) & (t < approve_retract)] - q[i0])) < 0.02 * before

    # The command slows down from the press on (never faster than at the press), is at rest within BRAKE_S
    # and no later command moves it until the retraction is approved.
    tc = np.array([c[0] for c in commands])
    qc = np.array([c[1] for c in commands])
    braking = (tc >= t_pressed) & (tc < t_pressed + BRAKE_S)
    step = np.abs(np.diff(qc[braking], axis=0)).max(axis=1)
    assert np.all(np.diff(step) <= 2e-5), step       # (the log keeps positions to 1e-5 rad)
    hold = (tc >= t_pressed + BRAKE_S) & (tc < approve_retract)
    assert hold.sum() > 400
    np.testing.assert_array_equal(qc[hold], np.repeat(qc[hold][:1], hold.sum(), axis=0))
    assert np.max(np.abs(qc[hold][0] - q[i0])) < 0.02 * before         # near where the arm was at the press

    clip = report["clips"][0]
    assert clip["status"] == "stopped" and clip["note"].startswith("stopped by scripted")
    assert report["status"] == "completed"                             # retracted, then no clip left
    assert types[-2:] == ["executed", "done"]
