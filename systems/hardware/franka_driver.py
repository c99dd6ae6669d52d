"""The robot-side driver: drake-franka-driver's LCM contract over franka-rs (``lapclip driver franka``).

It runs on the robot PC (or beside the diagram, on one PC) and speaks to the control box through
franka-rs, whose 1 kHz loop runs on a Rust thread (docs/reference/hardware.md: a 1 kHz loop in Python was
unreliable). The contract (channels, control mode, robot model, command expiry, command period) is the
``LcmContract`` the hardware station holds too (``contract.py``); the per-message logic (``CommandFilter``,
``status_message``, ``CommandPlayer``) is in ``franka_commands.py``. This module is the loop:

``FrankaDriver`` reads the robot once, starts a franka-rs joint target loop whose target is the measured
position (so the first motion is none), then every tick (``status_hz``, default 1 kHz) takes the newest
command, passes it through the filter (the tag with a shared key, replays, the contract, the joint range,
a jump from the measured position; ``CommandFilter``), hands an accepted one to franka-rs and publishes
PANDA_STATUS. A refused command is counted (``DriverStats.commands``) and logged (``RefusalLog``); the arm
holds. The bus and its reach are checked first (``command_auth``): a bus that can leave the host without a
key is refused, a host-only bus without one is served with a warning that any local process can command
the arm.
franka-rs shapes every target to ``fraction`` of the robot's velocity, acceleration and jerk limits, so an
unsmooth command never reaches the robot as a step. By default the accepted commands are replayed to it as
a 1 kHz ramp a fixed delay behind the newest (``CommandPlayer``, ``JointTargets.follow``), not as one new
target each (``feed="direct"``, ``move_to``): the diagram's stream comes in bursts, and a staircase target
is what tripped franka-sim's reflexes after late control cycles (``CommandPlayer``'s docstring). When
franka-rs's loop ends by itself (a reflex), the driver publishes the robot's mode and stops with
``DriverFault``; on ``stop()`` (Ctrl-C, SIGTERM) the target loop is stopped, which settles on the last
target: the arm holds.

franka-rs is an optional extra (``pip install -e '.[franka]'``); without it the command says so in one
line. Tests: tests/test_driver_commands.py (the filter and messages alone), tests/test_driver_franka.py
(the loop against franka-sim on 127.0.0.1).
"""

from __future__ import annotations

import os
import sys
import threading
import time
from collections import Counter
from dataclasses import dataclass, field

import numpy as np

from lapclip.systems.hardware.command_auth import bus_reach, describe_bus, key_or_refusal
from lapclip.systems.hardware.contract import LcmContract
from lapclip.systems.hardware.franka_commands import (
    MAX_JUMP_RAD,
    CommandFilter,
    CommandPlayer,
    RefusalLog,
    driver_status,
    status_message,
)

BACKENDS = ("robot", "impedance")
COUNTERS_PERIOD_US = 100_000   # the driver's counters (driver_status_channel) at 10 Hz
INBOX_CAPACITY = 200   # commands kept between two ticks (a flood beyond it loses its oldest, uncounted)
FEEDS = ("playback", "direct")


class DriverError(RuntimeError):
    """A set-up problem (franka-rs missing, robot unreachable): one line for the user."""


class DriverFault(RuntimeError):
    """The robot ended the motion by itself (a reflex, a lost connection)."""


@dataclass
class DriverConfig:
    """The robot-side driver's settings: where the robot and the bus are, the LCM contract it keeps, and
    how it hands commands to franka-rs."""

    # The control box's address (franka-sim: 127.0.0.1).
    robot_ip: str = "172.16.0.2"
    # The LCM URL the diagram's hardware station publishes on (its scenario's lcm_buses entry).
    lcm_url: str = "udpm://239.255.76.67:7667?ttl=0"
    # drake-franka-driver's LCM contract, the one the hardware station holds (scenario hardware.contract).
    contract: LcmContract = field(default_factory=LcmContract)
    # Budget of franka-rs's target shaping: this fraction of the robot's velocity, acceleration and jerk
    # limits (the Panda's on a Panda; the FR3's on an FR3 or franka-sim). A lost command packet is
    # extrapolated by the control box at frozen acceleration, and the next real packet then reads as a jerk
    # of about (fraction x the acceleration limit) / 1 ms: the jerk limit is 500 x the acceleration limit on
    # every joint of both robots, so 0.5 sits exactly at the reflex (measured against franka-sim: 6 runs of
    # 6 tripped at 5,012-5,094 rad/s^3 of 5,000). 0.4 leaves 20 %; at 0.2 the lag behind a 0.43 rad/s path was
    # ~2.7 deg, near the controller's 0.05 rad (2.9 deg) deviation limit.
    fraction: float = 0.4
    # PANDA_STATUS rate, Hz.
    status_hz: float = 1000.0
    # "robot": the robot's own joint controller tracks the shaped target (drake-franka-driver's position
    # mode); "impedance": franka-rs's joint impedance law.
    backend: str = "robot"
    # How accepted commands reach franka-rs: "playback" (CommandPlayer: the stream replayed as a ramp,
    # ``playback_delay_s`` behind the newest command) or "direct" (each command its new target, move_to).
    feed: str = "playback"
    playback_delay_s: float = 0.02
    # libfranka's real-time check: "enforce", "ignore", or "" (FRANKA_REALTIME decides).
    realtime: str = ""
    # SCHED_FIFO priority of franka-rs's 1 kHz thread (None: franka-rs's default).
    realtime_priority: int | None = None
    # Robot simulators only: move here (rad) before serving LCM, e.g. the scenario's q_home with the
    # instrument in the trocar. On the real bench a person guides the arm there; the driver never does.
    start_at: tuple | None = None
    # How long the move to start_at may take, s.
    start_timeout_s: float = 60.0
    # A command farther than this from the measured position (any joint) is refused and the arm holds:
    # the diagram's commands lead the arm by the shaping lag only (well under 0.05 rad), rad.
    max_jump_rad: float = MAX_JUMP_RAD

    def validate(self) -> None:
        """Raises ValueError, naming the field first (``contract.`` for the contract's)."""
        try:
            self.contract.validate()
        except ValueError as e:
            raise ValueError(f"contract.{e}") from None
        if not 0 < self.fraction <= 1:
            raise ValueError(f"fraction must be in (0, 1], got {self.fraction}")
        if not self.status_hz > 0:
            raise ValueError(f"status_hz must be > 0, got {self.status_hz}")
        if self.backend not in BACKENDS:
            raise ValueError(f"backend must be one of {', '.join(BACKENDS)}, got {self.backend!r}")
        if self.feed not in FEEDS:
            raise ValueError(f"feed must be 'playback' or 'direct', got {self.feed!r}")
        if not 0 <= self.playback_delay_s < self.contract.command_expiry_s:
            raise ValueError(f"playback_delay_s must be in [0, contract.command_expiry_s = "
                             f"{self.contract.command_expiry_s:g}), got {self.playback_delay_s}")
        if self.realtime not in ("", "enforce", "ignore"):
            raise ValueError(f"realtime must be 'enforce', 'ignore' or '', got {self.realtime!r}")
        if not self.start_timeout_s > 0:
            raise ValueError(f"start_timeout_s must be > 0, got {self.start_timeout_s}")
        if not (np.isfinite(self.max_jump_rad) and 0 < self.max_jump_rad <= 1.0):
            raise ValueError(f"max_jump_rad must be in (0, 1] rad, got {self.max_jump_rad}")
        try:
            bus_reach(self.lcm_url)
        except ValueError as e:
            raise ValueError(f"lcm_url {e}") from None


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

    def __init__(self, config: DriverConfig, lcm, *, pump: bool = True, clock=time.time, log=None):
        self.cfg = config
        self.lcm = lcm
        self.pump = pump
        self.clock = clock
        config.validate()
        try:   # a bus that can leave the host needs the key; a key file must be usable
            key = key_or_refusal(config.lcm_url, config.contract.key_file, "--key-file")
        except ValueError as e:
            raise DriverError(str(e)) from None
        self.filter = CommandFilter(config.contract, key=key, max_jump_rad=config.max_jump_rad)
        self.log = log or (lambda line: print(f"lapclip driver: {line}", file=sys.stderr, flush=True))
        self._refusal_log = RefusalLog()
        self._counters_utime = 0
        self.stats = DriverStats()
        self._lock = threading.Lock()
        self._inbox: list[bytes] = []   # (pump) the commands received since the last tick, in order
        self._stop = threading.Event()
        self.started = threading.Event()
        self._arm = None          # the running franka-rs target loop
        self._target = None
        self._player = CommandPlayer(config.contract.command_period_s, config.playback_delay_s) \
            if config.feed == "playback" else None

        def on_command(data):
            if self.pump:
                with self._lock:
                    self._inbox.append(data)
                    del self._inbox[:-INBOX_CAPACITY]
            else:
                self._obey(data)
                self.flush()
        lcm.Subscribe(config.contract.command_channel, on_command)

    def announce(self) -> str:
        """What the driver listens on and who may command it (the start's log line)."""
        bus = describe_bus(self.cfg.lcm_url)
        if self.filter.key is not None:
            return f"listening on {bus}; commands need a valid tag of the key {self.cfg.contract.key_file}"
        return (f"listening on {bus}; WARNING: no key, so any process on this host can command the arm "
                "(--key-file, docs/guide.md)")

    def stop(self) -> None:
        self._stop.set()

    def _connect(self):
        franka = import_franka()
        kwargs = {"realtime": self.cfg.realtime} if self.cfg.realtime else {}
        try:
            return franka, franka.Robot(self.cfg.robot_ip, **kwargs)
        except franka.FrankaError as e:
            raise DriverError(f"cannot connect to the robot at {self.cfg.robot_ip}: {e}") from None

    def _obey(self, data: bytes) -> None:
        """One command's wire bytes through the filter to franka-rs (``move_to`` is one write into its
        loop's slot). The jump check measures against the robot's state of this moment."""
        arm = self._arm
        if arm is None:
            return
        now = self.clock()
        q, why = self.filter.accept_data(data, int(now * 1e6), q_measured=np.asarray(arm.state().q, float))
        if q is None:
            line = self._refusal_log.note(why, time.monotonic())
            if line:
                self.log(line)
            return
        with self._lock:
            self._target = q
        if self._player is None:
            arm.move_to(q)
        else:
            arm.follow(self._player.push(q, time.monotonic()), dt=self.cfg.contract.command_period_s)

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
        msg = status_message(state, target, now, control_mode=self.cfg.contract.control_mode_bit)
        self.lcm.Publish(self.cfg.contract.status_channel, msg.encode())
        if now - self._counters_utime >= COUNTERS_PERIOD_US:
            self._counters_utime = now
            self.lcm.Publish(self.cfg.contract.driver_status_channel,
                             driver_status(self.filter.counts, now, self.filter.key is not None))
        s = self.stats
        s.modes[msg.robot_mode] += 1
        s.robot_success_rate_min = min(s.robot_success_rate_min, msg.control_command_success_rate)

    def _go_to_start(self, arm) -> np.ndarray:
        goal = np.asarray(self.cfg.start_at, float)
        if goal.shape != (7,) or np.any(goal < self.filter.q_lo) or np.any(goal > self.filter.q_hi):
            raise DriverError(f"start pose {goal.tolist()} is not 7 joint angles inside the "
                              f"{self.cfg.contract.model}'s range")
        arm.move_to(goal)
        t0 = time.monotonic()
        while time.monotonic() - t0 < self.cfg.start_timeout_s:
            st = arm.state()
            if self._stop.is_set():   # stopped on the way: hold where the arm is, not at the start pose
                here = np.asarray(st.q, float).copy()
                arm.move_to(here)
                return here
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
                        with self._lock:   # every one is checked and counted; the newest accepted wins
                            inbox, self._inbox = self._inbox, []
                        for data in inbox:
                            self._obey(data)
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


def run_in_thread(driver: FrankaDriver, timeout_s: float = 10.0, give_up=None) -> threading.Thread:
    """Starts ``driver.run()`` in a daemon thread and waits until its target loop is running (or
    ``give_up()`` says to stop waiting: the driver is then stopped and KeyboardInterrupt raised).
    The thread's exception, if any, is kept in ``thread.error``."""
    th = threading.Thread(target=lambda: _run_catching(driver, th), name="franka-driver", daemon=True)
    th.error = None
    th.start()
    t0 = time.monotonic()
    while not driver.started.is_set() and th.is_alive() and time.monotonic() - t0 < timeout_s:
        if give_up is not None and give_up():
            driver.stop()
            th.join(15)
            raise KeyboardInterrupt("interrupted while the driver started")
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
