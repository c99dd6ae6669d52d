"""The hardware command guard holds a STOP's command: a command that stays the same is approached at a_max and
stopped on, without the overshoot-and-swing an acceleration limit alone gives (systems/hardware/panda_lcm.py)."""

import numpy as np
import pytest

from lapclip.models.robot import Q_HOME
from lapclip.systems.hardware.panda_lcm import CommandGuard

DT = 1e-3


@pytest.mark.parametrize("speed, lag", [(0.13, 1e-3), (0.5, 1e-2)])
def test_a_held_command_behind_the_moving_one_is_reached_without_swinging_past_it(speed, lag):
    g = CommandGuard(DT)
    last, step = np.array(Q_HOME, float), np.full(7, speed * DT)
    for _ in range(200):  # moving at ``speed`` rad/s on every joint
        last, step, why = g.guard(last, step, last + speed * DT, last, "")
        assert why == "ok"
    hold = last - lag  # STOP latched the measured position, which lags the command
    offsets, swing = [], []
    for _ in range(2000):
        last, step, why = g.guard(last, step, hold, hold, "", still=True)
        offsets.append(last - hold)
        swing.append(step)
    offsets = np.array(offsets)
    a = np.array([15.0, 7.5, 10.0, 12.5, 15.0, 20.0, 20.0]) * 0.95
    # It must brake first (at most the Panda's a_max: v^2 / 2a past where it was), then it comes back to the
    # hold without passing it by more than a micro-radian, and stays there.
    assert np.all(offsets.max(axis=0) <= lag + speed ** 2 / (2 * a) + 1e-6)
    assert offsets.min() > -2e-6
    np.testing.assert_array_equal(offsets[-100:], 0.0)
    assert int(np.argmax(np.all(np.abs(offsets) < 1e-6, axis=1))) < 250     # settled within 250 ms


def test_without_still_a_moving_command_is_tracked_as_before():
    g = CommandGuard(DT)
    last, step = np.array(Q_HOME, float), np.zeros(7)
    targets = Q_HOME + 0.05 * (1 - np.cos(np.linspace(0, np.pi, 500)))[:, None] * np.ones(7)  # from rest, smooth
    for q in targets:
        last, step, why = g.guard(last, step, q, q, "")
        assert why == "ok"
    assert np.max(np.abs(last - targets[-1])) < 1e-9
