"""The robot-side driver: drake-franka-driver's LCM contract over franka-rs (``lapclip driver franka``).

It runs on the robot PC (or beside the diagram, on one PC) and speaks to the control box through
franka-rs, whose 1 kHz loop runs on a Rust thread (hardware-notes.md: a 1 kHz loop in Python was
unreliable). This module is the driver's Python side, in three parts that are tested alone:

- ``CommandFilter``: which PANDA_COMMAND messages are obeyed. As drake-franka-driver in position mode:
  the command's ``control_mode_expected`` must be position, ``num_joint_position`` 7 (and the array that
  long), every value finite, and its ``utime`` within ``expire_sec`` of the driver's WALL clock (a
  simulation-time stamp is decades off and is dropped). Beyond the contract it drops a command outside
  the model's joint range (``--model panda|fr3``). A dropped command changes nothing: the robot keeps
  the last accepted target, i.e. holds.
- ``status_message``: the lcmt_panda_status of one robot state (robot_mode with libfranka's numbering,
  4 = reflex; ``control_command_success_rate``; ``robot_utime`` from the robot's clock).
- ``FrankaDriver``: the loop. It reads the robot once, starts a franka-rs joint target loop whose target
  is the measured position (so the first motion is none), then every tick (``status_hz``, default 1 kHz)
  takes the newest command, passes it through the filter, hands an accepted one to franka-rs and
  publishes PANDA_STATUS. franka-rs shapes every target to ``fraction`` of the robot's velocity,
  acceleration and jerk limits, so an unsmooth command never reaches the robot as a step. By default
  the accepted commands are replayed to it as a 1 kHz ramp a fixed delay behind the newest
  (``CommandPlayer``, ``JointTargets.follow``), not as one new target each (``feed="direct"``,
  ``move_to``): the diagram's stream comes in bursts, and a staircase target is what tripped franka-sim's
  reflexes after late control cycles (``CommandPlayer``'s docstring). When franka-rs's loop ends by
  itself (a reflex), the driver publishes the robot's mode and stops with ``DriverFault``; on ``stop()``
  (Ctrl-C, SIGTERM) the target loop is stopped, which settles on the last target: the arm holds.

franka-rs is an optional extra (``pip install -e '.[franka]'``); without it the command says so in one
line. Tests: tests/test_driver_franka.py (the filter and messages alone; the loop against franka-sim
on 127.0.0.1).
"""

from __future__ import annotations

import os
import threading
import time
from collections import Counter
from dataclasses import dataclass, field

import numpy as np

from lapclip.models.robot import PandaLimits

CONTROL_MODE_POSITION = 1     # drake-franka-driver's kPosition bit
ROBOT_MODES = {"other": 0, "idle": 1, "move": 2, "guiding": 3, "reflex": 4, "user_stopped": 5,
               "automatic_error_recovery": 6}   # libfranka's RobotMode, as lcmt_panda_status numbers it
REFLEX = ROBOT_MODES["reflex"]
# The FR3's joint range (its URDF, as franka-sim serves it; Franka's FR3 datasheet), rad.
FR3_Q_MIN = np.array([-2.7501, -1.7918, -2.9065, -3.0481, -2.8101, 0.5409, -3.0196])
FR3_Q_MAX = np.array([2.7501, 1.7918, 2.9065, -0.1458, 2.8101, 4.5205, 3.0196])
RANGE_MARGIN_RAD = 0.01       # a command this close to a joint stop is still refused


class DriverError(RuntimeError):
    """A set-up problem (franka-rs missing, robot unreachable): one line for the user."""


class DriverFault(RuntimeError):
    """The robot ended the motion by itself (a reflex, a lost connection)."""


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


class CommandFilter:
    """Decides which PANDA_COMMAND messages the driver obeys (module docstring)."""

    def __init__(self, model: str = "panda", expire_sec: float = 0.1):
        if not expire_sec > 0:
            raise ValueError(f"expire_sec must be > 0, got {expire_sec}")
        self.q_lo, self.q_hi = joint_range(model)
        self.expire_us = int(expire_sec * 1e6)
        self.counts: Counter = Counter()

    def accept(self, msg, now_us: int) -> tuple[np.ndarray | None, str]:
        """(joint target or None, reason); counts every reason in ``counts``."""
        q, why = self._check(msg, now_us)
        self.counts[why] += 1
        return q, why

    def _check(self, msg, now_us: int):
        if not msg.control_mode_expected & CONTROL_MODE_POSITION:
            return None, "wrong control mode"
        if msg.num_joint_position != 7 or len(msg.joint_position) != 7:
            return None, "wrong size"
        if abs(int(msg.utime) - int(now_us)) > self.expire_us:
            return None, "expired"
        q = np.asarray(msg.joint_position, float)
        if not np.all(np.isfinite(q)):
            return None, "not finite"
        if np.any(q < self.q_lo) or np.any(q > self.q_hi):
            return None, "outside the joint range"
        return q, "ok"

    def success_rate(self) -> float:
        n = sum(self.counts.values())
        return 1.0 if n == 0 else self.counts["ok"] / n


def status_message(state, q_target, now_us: int, command_success_rate: float | None = None):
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
    msg.control_mode = CONTROL_MODE_POSITION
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


@dataclass
class DriverConfig:
    robot_ip: str = "172.16.0.2"
    lcm_url: str = "udpm://239.255.76.67:7667?ttl=0"
    model: str = "panda"
    expire_sec: float = 0.1
    # Budget of franka-rs's target shaping: this fraction of the robot's velocity, acceleration and jerk
    # limits (the Panda's on a Panda; the FR3's on an FR3 or franka-sim). A lost command packet is
    # extrapolated by the control box at frozen acceleration, and the next real packet then reads as a jerk
    # of about (fraction x the acceleration limit) / 1 ms: the jerk limit is 500 x the acceleration limit on
    # every joint of both robots, so 0.5 sits exactly at the reflex (measured against franka-sim: 6 runs of
    # 6 tripped at 5,012-5,094 rad/s^3 of 5,000). 0.4 leaves 20 %; at 0.2 the lag behind a 0.43 rad/s path was
    # ~2.7 deg, near the controller's 0.05 rad (2.9 deg) deviation limit.
    fraction: float = 0.4
    status_hz: float = 1000.0
    status_channel: str = "PANDA_STATUS"
    command_channel: str = "PANDA_COMMAND"
    # "robot": the robot's own joint controller tracks the shaped target (drake-franka-driver's position
    # mode); "impedance": franka-rs's joint impedance law.
    backend: str = "robot"
    # How accepted commands reach franka-rs: "playback" (CommandPlayer: the stream replayed as a ramp,
    # ``playback_delay_s`` behind the newest command) or "direct" (each command its new target, move_to).
    feed: str = "playback"
    playback_delay_s: float = 0.02
    command_period_s: float = 0.001   # the diagram's publish period (scenario time_step)
    realtime: str = ""            # "enforce" | "ignore" | "" (FRANKA_REALTIME decides)
    # SCHED_FIFO priority of franka-rs's 1 kHz thread (None: franka-rs's default).
    realtime_priority: int | None = None
    # Robot simulators only: move here (rad) before serving LCM, e.g. the scenario's q_home with the
    # instrument in the trocar. On the real bench a person guides the arm there; the driver never does.
    start_at: tuple | None = None
    start_timeout_s: float = 60.0


@dataclass
class DriverStats:
    """What the loop measured (the closing figures of a run)."""

    ticks: int = 0
    wall_s: float = 0.0
    max_gap_s: float = 0.0
    max_tracking_rad: float = 0.0         # |q - q_d| (robot's desired) over the run
    robot_success_rate_min: float = 1.0   # the robot's control_command_success_rate
    modes: Counter = field(default_factory=Counter)
    commands: Counter = field(default_factory=Counter)

    @property
    def loop_hz(self) -> float:
        return self.ticks / self.wall_s if self.wall_s > 0 else 0.0

    def as_dict(self) -> dict:
        return {"ticks": self.ticks, "wall_s": round(self.wall_s, 3), "loop_hz": round(self.loop_hz, 1),
                "max_gap_ms": round(1e3 * self.max_gap_s, 2),
                "max_tracking_mrad": round(1e3 * self.max_tracking_rad, 3),
                "robot_command_success_rate_min": round(self.robot_success_rate_min, 4),
                "robot_modes": dict(self.modes), "commands": dict(self.commands)}


def import_franka():
    try:
        import franka  # noqa: PLC0415 - optional extra
    except ImportError:
        raise DriverError("the franka-rs package is not installed: pip install -e '.[franka]' "
                          "(or pip install franka-rs==0.4.0)") from None
    return franka


class FrankaDriver:
    """The driver loop (module docstring). ``lcm``: a DrakeLcm; ``pump``: whether this loop calls
    ``lcm.HandleSubscriptions`` and publishes. False when another thread handles that DrakeLcm (the
    diagram on the same memq://): then each command is obeyed, and a status published, inside that
    thread's command callback (see ``flush``); this loop only watches the robot."""

    def __init__(self, config: DriverConfig, lcm, *, pump: bool = True, clock=time.time):
        self.cfg = config
        self.lcm = lcm
        self.pump = pump
        self.clock = clock
        self.filter = CommandFilter(config.model, config.expire_sec)
        self.stats = DriverStats()
        self._lock = threading.Lock()
        self._newest = None
        self._stop = threading.Event()
        self.started = threading.Event()
        from drake import lcmt_panda_command

        if config.feed not in ("playback", "direct"):
            raise ValueError(f"feed must be 'playback' or 'direct', got {config.feed!r}")
        self._arm = None          # the running franka-rs target loop
        self._target = None
        self._player = CommandPlayer(config.command_period_s, config.playback_delay_s) \
            if config.feed == "playback" else None

        def on_command(data):
            msg = lcmt_panda_command.decode(data)
            if self.pump:
                with self._lock:
                    self._newest = msg
            else:
                self._obey(msg)
                self.flush()
        lcm.Subscribe(config.command_channel, on_command)

    def stop(self) -> None:
        self._stop.set()

    def _connect(self):
        franka = import_franka()
        kwargs = {"realtime": self.cfg.realtime} if self.cfg.realtime else {}
        try:
            return franka, franka.Robot(self.cfg.robot_ip, **kwargs)
        except franka.FrankaError as e:
            raise DriverError(f"cannot connect to the robot at {self.cfg.robot_ip}: {e}") from None

    def _obey(self, msg) -> None:
        """One command through the filter to franka-rs (``move_to`` is one write into its loop's slot)."""
        arm = self._arm
        if arm is None:
            return
        now = self.clock()
        q, _ = self.filter.accept(msg, int(now * 1e6))
        if q is not None:
            with self._lock:
                self._target = q
            if self._player is None:
                arm.move_to(q)
            else:
                arm.follow(self._player.push(q, time.monotonic()), dt=self.cfg.command_period_s)

    def flush(self) -> None:
        """With ``pump=False`` (in-process, see the class doc): publish the robot's current status from the
        calling thread, which must be the one that handles the DrakeLcm (DrakeLcm is not thread-safe: a
        second thread publishing while another handled crashed the process). Called from the command
        callback, so commands reach the robot and status reaches the diagram at the diagram's own rate
        even when this driver's thread waits for the GIL, and by whoever waits for the first status."""
        arm = self._arm
        if arm is None or not self.started.is_set():
            return
        with self._lock:
            target = self._target
        self._publish(arm.state(), target)

    def _publish(self, state, target) -> None:
        now = int(self.clock() * 1e6)
        msg = status_message(state, target, now)
        self.lcm.Publish(self.cfg.status_channel, msg.encode())
        s = self.stats
        s.modes[msg.robot_mode] += 1
        s.robot_success_rate_min = min(s.robot_success_rate_min, msg.control_command_success_rate)

    def _go_to_start(self, arm) -> np.ndarray:
        goal = np.asarray(self.cfg.start_at, float)
        if goal.shape != (7,) or np.any(goal < self.filter.q_lo) or np.any(goal > self.filter.q_hi):
            raise DriverError(f"start pose {goal.tolist()} is not 7 joint angles inside the {self.cfg.model}'s range")
        arm.move_to(goal)
        t0 = time.monotonic()
        while time.monotonic() - t0 < self.cfg.start_timeout_s:
            st = arm.state()
            if not arm.running:
                raise DriverFault(f"the robot ended the motion to the start pose (mode {st.robot_mode})")
            # At the goal and with franka-rs's generator at rest (its desired velocity; the measured one
            # chatters on franka-sim's joint 7): the diagram then latches a position the arm holds, not one
            # it is still braking past (a first command behind a moving generator).
            if np.max(np.abs(np.asarray(st.q) - goal)) < 5e-3 and np.max(np.abs(np.asarray(st.dq_d))) < 1e-3:
                return goal
            time.sleep(0.01)
        raise DriverFault(f"the arm did not reach the start pose within {self.cfg.start_timeout_s:g} s")

    def run(self, duration_s: float | None = None) -> DriverStats:
        """Runs until ``stop()``, ``duration_s`` or a fault. Returns the stats.

        Raises:
            DriverError (set-up), DriverFault (the robot ended the motion: a reflex, a lost link).
        """
        policy = _scheduling()
        franka, robot = self._connect()
        state = robot.read_once()
        target = np.asarray(state.q, float).copy()
        period = 1.0 / self.cfg.status_hz
        s = self.stats
        try:
            # max_deviation: franka-rs ends the loop when q strays this far from where it started; the
            # procedure travels further than its default 1 rad, and the joint range is checked here.
            extra = {} if self.cfg.realtime_priority is None else {"realtime_priority": self.cfg.realtime_priority}
            with robot.joint_targets(fraction=self.cfg.fraction, backend=self.cfg.backend,
                                     max_deviation=2 * np.pi, **extra) as arm:
                arm.move_to(target)
                _after_start(policy, self.cfg.realtime_priority)
                if self.cfg.start_at is not None:
                    target = self._go_to_start(arm)
                self._target = target
                self._arm = arm
                self.started.set()
                t0 = last = time.monotonic()
                self._t0 = t0
                next_tick = t0
                while not self._stop.is_set():
                    if duration_s is not None and last - t0 >= duration_s:
                        break
                    if self.pump:
                        self.lcm.HandleSubscriptions(0)
                        with self._lock:
                            msg, self._newest = self._newest, None
                        if msg is not None:
                            self._obey(msg)
                    state = arm.state()
                    if not arm.running:
                        self._arm = None
                        if self.pump:
                            self._publish(robot.read_once(), self._target)
                        raise DriverFault(f"the robot ended the motion (mode {state.robot_mode}; "
                                          f"errors: {', '.join(state.last_motion_errors) or 'none reported'})")
                    if self.pump:   # (in-process: the command callback publishes, see flush)
                        self._publish(state, self._target)
                    s.max_tracking_rad = max(s.max_tracking_rad, float(np.max(np.abs(np.asarray(state.q) - state.q_d))))
                    s.ticks += 1
                    now = time.monotonic()
                    s.max_gap_s = max(s.max_gap_s, now - last)
                    last = now
                    next_tick += period
                    if next_tick > now:
                        time.sleep(next_tick - now)
                    else:
                        next_tick = now
        except franka.ControlException as e:
            raise DriverFault(f"the robot aborted the motion: {getattr(e, 'reason', e)}") from None
        finally:
            self._arm = None
            s.commands = Counter(self.filter.counts)
            if getattr(self, "_t0", None) is not None:
                s.wall_s = time.monotonic() - self._t0
        return s


def _scheduling():
    """This thread's (policy, priority), or None where the OS does not say."""
    try:
        return os.sched_getscheduler(0), os.sched_getparam(0).sched_priority
    except (AttributeError, OSError):
        return None


def _after_start(policy, loop_priority: int | None) -> None:
    """Undo what connecting did to this Python thread, and keep franka-rs's helper below its loop.

    franka-rs's Robot() (as libfranka) moves the calling thread to SCHED_FIFO 99 where the OS allows it.
    For this thread, which runs Python (and its garbage collector) at 1 kHz beside the whole diagram,
    that is above franka-rs's own 1 kHz control thread (``realtime_priority``, e.g. 40), where a long Python
    step could hold off the control loop. (The lost-cycle bursts seen against franka-sim turned out to be
    this VM's own stalls, tests/franka_sim/latency.py; the priority is wrong either way.) So this thread
    goes back to its own policy, and the ``follow`` helper thread, started from it at 99, gets no more than
    the loop's priority (it only wakes to hand over one row per ms).
    """
    if policy is not None:
        try:
            os.sched_setscheduler(0, policy[0], os.sched_param(policy[1]))
        except (AttributeError, OSError):
            pass
    try:
        names = {}
        for tid in os.listdir("/proc/self/task"):
            with open(f"/proc/self/task/{tid}/comm") as f:
                names[int(tid)] = f.read().strip()
    except (OSError, ValueError):
        return
    if loop_priority is None:   # franka-rs's default: read it off its control thread
        loops = [os.sched_getparam(t).sched_priority for t, n in names.items() if n.startswith("franka-joint")]
        if not loops:
            return
        loop_priority = min(loops)
    for tid, name in names.items():
        try:
            if name.startswith("franka-py-") and os.sched_getparam(tid).sched_priority > loop_priority:
                os.sched_setscheduler(tid, os.SCHED_FIFO if loop_priority > 0 else os.SCHED_OTHER,
                                      os.sched_param(loop_priority))
        except OSError:
            continue


def run_in_thread(driver: FrankaDriver, timeout_s: float = 10.0) -> threading.Thread:
    """Starts ``driver.run()`` in a daemon thread and waits until its target loop is running.
    The thread's exception, if any, is kept in ``thread.error``."""
    th = threading.Thread(target=lambda: _run_catching(driver, th), name="franka-driver", daemon=True)
    th.error = None
    th.start()
    t0 = time.monotonic()
    while not driver.started.is_set() and th.is_alive() and time.monotonic() - t0 < timeout_s:
        time.sleep(0.01)
    if th.error is not None:
        raise th.error
    if not driver.started.is_set():
        driver.stop()
        raise DriverError(f"the driver did not start within {timeout_s:g} s")
    return th


def _run_catching(driver, th):
    try:
        driver.run()
    except Exception as e:  # noqa: BLE001 - handed to the caller
        th.error = e
