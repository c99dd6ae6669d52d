"""The software STOP's brake: the command comes to rest at the joints' acceleration limits.

A stop cannot be a step of the command: from 0.19 rad/s to rest in one 1 ms period asks the arm's big joints
for hundreds of N m (beyond their 87 N m), and a real Panda answers a command that jumps like that with a
reflex error. :func:`brake_step` instead lowers the command's velocity along its own direction (the joints
stay synchronised, so the tool keeps to its instantaneous path through the trocar) by a constant
deceleration: the first joint to reach its limit ``a_brake`` sets it. From 0.19 rad/s the command is at rest
within 30 ms (panda_joint2, 7.5 rad/s^2) and within 0.5 v^2 / a (2.4 mrad) of where it was.
"""

from __future__ import annotations

import numpy as np

# The share of each joint's acceleration limit (models/robot PandaLimits.a_max) the brake uses.
BRAKE_ACCELERATION_FRACTION = 0.9


def brake_step(q: np.ndarray, v: np.ndarray, a_brake: np.ndarray, dt: float) -> tuple[np.ndarray, np.ndarray]:
    """One period of braking: (q, v) of the command -> (q', v'), new arrays; v' = 0 once at rest.

    Args:
        q: (7,) commanded positions (rad).
        v: (7,) the command's velocity (rad/s).
        a_brake: (7,) deceleration limits (rad/s^2), positive.
        dt: the period (s).
    """
    speed_ratio = float(np.max(np.abs(v) / a_brake))   # the time to rest at the limiting joint's limit (s)
    if speed_ratio <= dt:
        v_next = np.zeros_like(v)
    else:
        v_next = v * (1.0 - dt / speed_ratio)
    return q + 0.5 * (v + v_next) * dt, v_next
