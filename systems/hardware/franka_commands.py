"""The robot-side driver's per-message logic, each part tested alone (tests/test_driver_commands.py).

- ``CommandFilter``: which PANDA_COMMAND messages are obeyed. As drake-franka-driver in position mode:
  the command's ``control_mode_expected`` must be the contract's mode, ``num_joint_position`` 7 (and the
  array that long), every value finite, and its ``utime`` within the contract's ``command_expiry_s`` of
  the driver's WALL clock (a simulation-time stamp is decades off and is dropped). Beyond the contract it
  drops, with a key (``command_auth``), a command without a valid tag ("untagged", "wrong tag"); a command
  not newer than the last accepted one ("replayed"); one outside the model's joint range (``model:
  panda|fr3``); and one farther than ``max_jump_rad`` from the measured position ("jump", whoever sent
  it). A dropped command changes nothing: the robot keeps the last accepted target, i.e. holds.
- ``RefusalLog``: the driver's log line for refusals (the first of each reason at once, then a count per
  reason at most once a second).
- ``status_message``: the lcmt_panda_status of one robot state (robot_mode with libfranka's numbering,
  4 = reflex; ``control_command_success_rate``; ``robot_utime`` from the robot's clock).
- ``CommandPlayer``: the shaping of the accepted stream before franka-rs sees it, a 1 kHz ramp a fixed
  delay behind the newest command (its docstring says why).

The driver loop that uses them is ``franka_driver.FrankaDriver``; the contract is ``contract.LcmContract``
(docs/reference/hardware.md).
"""

from __future__ import annotations

from collections import Counter
from struct import error as struct_error

import numpy as np

from lapclip.models.robot import PandaLimits
from lapclip.systems.hardware.contract import CONTROL_MODE_POSITION, LcmContract

ROBOT_MODES = {"other": 0, "idle": 1, "move": 2, "guiding": 3, "reflex": 4, "user_stopped": 5,
               "automatic_error_recovery": 6}   # libfranka's RobotMode, as lcmt_panda_status numbers it
REFLEX = ROBOT_MODES["reflex"]
# The FR3's joint range (its URDF, as franka-sim serves it; Franka's FR3 datasheet), rad.
FR3_Q_MIN = np.array([-2.7501, -1.7918, -2.9065, -3.0481, -2.8101, 0.5409, -3.0196])
FR3_Q_MAX = np.array([2.7501, 1.7918, 2.9065, -0.1458, 2.8101, 4.5205, 3.0196])
RANGE_MARGIN_RAD = 0.01       # a command this close to a joint stop is still refused


def joint_range(model: str) -> tuple[np.ndarray, np.ndarray]:
    """(q_min, q_max) the driver accepts for ``model`` ('panda' or 'fr3'), inside the stops by a margin."""
    if model == "panda":
        lim = PandaLimits()
        lo, hi = lim.q_min, lim.q_max
    elif model == "fr3":
        lo, hi = FR3_Q_MIN, FR3_Q_MAX
    else:
        raise ValueError(f"unknown robot model {model!r} (panda or fr3)")
    return lo + RANGE_MARGIN_RAD, hi - RANGE_MARGIN_RAD


# Refusal reasons (the keys of CommandFilter.counts besides "ok"), in the order they are checked.
REFUSALS = ("untagged", "wrong tag", "not a command", "wrong control mode", "wrong size", "expired",
            "replayed", "not finite", "outside the joint range", "jump")
MAX_JUMP_RAD = 0.15   # a command this far (any joint) from the measured position is refused, rad


class CommandFilter:
    """Decides which PANDA_COMMAND messages the driver obeys (module docstring), by ``contract``
    (default: ``LcmContract()``, the Panda in position mode). ``key``: the shared key (command_auth); with
    one, ``accept_data`` refuses wire bytes without a valid tag. ``max_jump_rad``: the bound on the distance
    from the measured position (None: not checked)."""

    def __init__(self, contract: LcmContract | None = None, *, key: bytes | None = None,
                 max_jump_rad: float | None = MAX_JUMP_RAD):
        contract = LcmContract() if contract is None else contract
        contract.validate()
        if max_jump_rad is not None and not (np.isfinite(max_jump_rad) and max_jump_rad > 0):
            raise ValueError(f"max_jump_rad must be a positive angle, got {max_jump_rad}")
        self.mode_bit = contract.control_mode_bit
        self.channel = contract.command_channel
        self.q_lo, self.q_hi = joint_range(contract.model)
        self.expire_us = int(contract.command_expiry_s * 1e6)
        self.key = key
        self.max_jump = max_jump_rad
        self.last_utime: int | None = None
        self.counts: Counter = Counter()

    def accept_data(self, data: bytes, now_us: int, q_measured=None) -> tuple[np.ndarray | None, str]:
        """The wire bytes of one PANDA_COMMAND: the tag (with a key), then ``accept``."""
        from drake import lcmt_panda_command

        from lapclip.systems.hardware.command_auth import split, verify

        body = bytes(data)   # (without a key, a tag is not looked for: LCM's decoder ignores a trailer)
        if self.key is not None:
            body, tag = split(body)
            why = verify(self.key, self.channel, body, tag)
            if why != "ok":
                self.counts[why] += 1
                return None, why
        try:
            msg = lcmt_panda_command.decode(body)
        except (ValueError, OSError, EOFError, TypeError, struct_error):
            self.counts["not a command"] += 1
            return None, "not a command"
        return self.accept(msg, now_us, q_measured)

    def accept(self, msg, now_us: int, q_measured=None) -> tuple[np.ndarray | None, str]:
        """(joint target or None, reason) of a decoded command; counts every reason in ``counts``.
        ``q_measured``: the robot's measured position (the jump check; None: not checked)."""
        q, why = self._check(msg, now_us, q_measured)
        self.counts[why] += 1
        if q is not None:
            self.last_utime = int(msg.utime)
        return q, why

    def _check(self, msg, now_us: int, q_measured):
        if not msg.control_mode_expected & self.mode_bit:
            return None, "wrong control mode"
        if msg.num_joint_position != 7 or len(msg.joint_position) != 7:
            return None, "wrong size"
        if abs(int(msg.utime) - int(now_us)) > self.expire_us:
            return None, "expired"
        if self.last_utime is not None and int(msg.utime) <= self.last_utime:
            return None, "replayed"
        q = np.asarray(msg.joint_position, float)
        if not np.all(np.isfinite(q)):
            return None, "not finite"
        if np.any(q < self.q_lo) or np.any(q > self.q_hi):
            return None, "outside the joint range"
        if self.max_jump is not None and q_measured is not None:
            gap = np.abs(q - np.asarray(q_measured, float))
            if not np.all(gap <= self.max_jump):   # (a NaN measurement refuses too)
                return None, "jump"
        return q, "ok"

    def refusals(self) -> dict:
        """{reason: count} of the refused commands."""
        return {k: v for k, v in self.counts.items() if k != "ok"}

    def success_rate(self) -> float:
        n = sum(self.counts.values())
        return 1.0 if n == 0 else self.counts["ok"] / n


class RefusalLog:
    """The driver's log lines about refused commands: the first of each reason at once, then at most one
    line per ``period_s`` with the counts since the last line (a foreign publisher at 1 kHz must not flood
    the log, nor go unmentioned)."""

    def __init__(self, period_s: float = 1.0):
        self.period = float(period_s)
        self._seen: set[str] = set()
        self._pending: Counter = Counter()
        self._last = -np.inf

    def note(self, why: str, now_s: float) -> str | None:
        """The line to print for one refusal (``why``) at ``now_s``, or None for now."""
        if why == "ok":
            return None
        self._pending[why] += 1
        if why not in self._seen or now_s - self._last >= self.period:
            self._seen.add(why)
            counts = ", ".join(f"{k}: {v}" for k, v in sorted(self._pending.items()))
            self._pending.clear()
            self._last = now_s
            return f"refused PANDA_COMMAND ({why}); refused since the last line: {counts}; the arm holds"
        return None


def driver_status(counts, now_us: int, keyed: bool) -> bytes:
    """The driver's counters on ``LcmContract.driver_status_channel`` (JSON): accepted commands, refusals
    by reason, whether commands need a tag."""
    import json

    refused = {k: int(v) for k, v in sorted(counts.items()) if k != "ok"}
    return json.dumps({"utime": int(now_us), "accepted": int(counts.get("ok", 0)), "refused": refused,
                       "refused_total": sum(refused.values()), "tag_required": bool(keyed)}).encode()


def status_message(state, q_target, now_us: int, command_success_rate: float | None = None,
                   control_mode: int = CONTROL_MODE_POSITION):
    """lcmt_panda_status of a franka-rs RobotState (or any object with q, dq, q_d, dq_d, ddq_d, tau_J,
    tau_J_d, tau_ext_hat_filtered, robot_mode (str), time (s), control_command_success_rate)."""
    from drake import lcmt_panda_status

    msg = lcmt_panda_status()
    msg.utime = int(now_us)
    msg.num_joints = 7
    msg.joint_position = [float(v) for v in state.q]
    msg.joint_position_desired = [float(v) for v in (state.q_d if q_target is None else q_target)]
    msg.joint_velocity = [float(v) for v in state.dq]
    msg.joint_velocity_desired = [float(v) for v in state.dq_d]
    msg.joint_acceleration_desired = [float(v) for v in state.ddq_d]
    msg.joint_torque = [float(v) for v in state.tau_J]
    msg.joint_torque_desired = [float(v) for v in state.tau_J_d]
    msg.joint_torque_external = [float(v) for v in state.tau_ext_hat_filtered]
    rate = state.control_command_success_rate if command_success_rate is None else command_success_rate
    msg.control_command_success_rate = float(rate)
    msg.robot_mode = ROBOT_MODES.get(str(state.robot_mode), 0)
    msg.robot_utime = int(round(float(state.time) * 1e6))
    msg.control_mode = int(control_mode)
    return msg


class CommandPlayer:
    """Plays the command stream back at its own rate, a fixed delay behind the newest command.

    The diagram publishes one command per ``period_s`` of its time, but in bursts: its simulator runs
    ahead and sleeps, so a dozen commands arrive within a millisecond and then none for ten. Handed to
    franka-rs one by one (``move_to``), such a stream is a staircase: franka-rs's generator catches up
    with each stair and brakes onto it, and a control cycle that is late at that moment (the control
    box then extrapolates, and franka-rs re-anchors on that echo, past the stair) turned into a
    velocity step the robot refused (franka-sim: ``joint_motion_generator_velocity_discontinuity``,
    13-24 rad/s^2 of 10, 3 runs of 24 at low joint speed). Played back as a ramp, one row per
    millisecond (``JointTargets.follow``), the target never stops ahead of a moving generator.

    ``push`` takes each accepted command and returns the rows to follow from now (row i at i x
    ``period_s``): from where playback is, through every buffered command, to the newest, which is then
    held. Playback runs ``delay_s`` behind the newest command, at a rate nudged within
    [``min_rate``, ``max_rate``] to keep that lag (a diagram that stalls drains the buffer, the target
    holds, and playback then resumes slower until the lag is rebuilt). The rows are the commands
    themselves, linearly interpolated: the target never passes the newest accepted command.
    """

    def __init__(self, period_s: float = 0.001, delay_s: float = 0.02, min_rate: float = 0.8,
                 max_rate: float = 1.25, capacity: int = 2000):
        if not (period_s > 0 and delay_s >= 0 and 0 < min_rate <= 1 <= max_rate):
            raise ValueError("CommandPlayer needs period_s > 0, delay_s >= 0 and 0 < min_rate <= 1 <= max_rate")
        self.period = float(period_s)
        self.lag = float(delay_s) / self.period          # in commands
        self.min_rate, self.max_rate = float(min_rate), float(max_rate)
        self.capacity = int(capacity)
        self._q: list[np.ndarray] = []   # buffered commands; index 0 is command number self._k0
        self._k0 = 0
        self._s = 0.0                    # playback position (command number) at time self._t
        self._t = 0.0
        self._rate = 1.0

    @property
    def newest(self) -> int:
        return self._k0 + len(self._q) - 1

    def position(self, now: float) -> float:
        """Where playback is at ``now`` (command number, fractional), never past the newest command."""
        if not self._q:
            return 0.0
        return min(self._s + self._rate * (now - self._t) / self.period, float(self.newest))

    def _at(self, s: float) -> np.ndarray:
        i = min(max(s - self._k0, 0.0), len(self._q) - 1.0)
        lo = int(np.floor(i))
        hi = min(lo + 1, len(self._q) - 1)
        w = i - lo
        return (1.0 - w) * self._q[lo] + w * self._q[hi]

    def push(self, q, now: float) -> np.ndarray:
        q = np.asarray(q, float).copy()
        if not self._q:
            self._q, self._k0, self._s, self._t = [q], 0, 0.0, now
            return q[None, :]
        s = self.position(now)
        self._q.append(q)
        behind = self.newest - s
        # The rate follows the lag slowly (each burst of the diagram moves the instantaneous lag by its own
        # length: a fast rate law turned that jitter into +-25 % of the commanded velocity, which franka-rs
        # then shaped as stop-and-go again), and at once when the buffer runs low.
        want = float(np.clip(1.0 + 0.25 * (behind - self.lag) / max(self.lag, 1.0), self.min_rate, self.max_rate))
        self._rate = want if behind < 0.5 * self.lag else self._rate + 0.01 * (want - self._rate)
        self._s, self._t = s, now
        drop = int(np.floor(s)) - self._k0 - 1
        if drop > 0 or len(self._q) > self.capacity:
            drop = max(drop, len(self._q) - self.capacity)
            del self._q[:drop]
            self._k0 += drop
        n = int(np.ceil(behind / self._rate)) + 1
        ss = np.minimum(s + self._rate * np.arange(n), self.newest)
        return np.array([self._at(x) for x in ss])
