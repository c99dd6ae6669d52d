"""Helpers of the tests that run the driver against franka-sim (tests/test_driver_franka.py): a PANDA_COMMAND
maker, the driver on an in-process bench, the `lapclip run` command line, and the reading of a run's log.
The franka-sim server fixture itself is franka_sim_server.py."""

import time
from types import SimpleNamespace

import numpy as np
import pytest
from drake import lcmt_panda_command, lcmt_panda_status
from pydrake.lcm import DrakeLcm

from lapclip.systems.hardware.contract import LcmContract
from lapclip.systems.hardware.franka_driver import DriverConfig, FrankaDriver, run_in_thread


def command(q, utime=None, mode=1, n=7):
    msg = lcmt_panda_command()
    msg.utime = int(time.time() * 1e6) if utime is None else int(utime)
    msg.control_mode_expected = mode
    msg.num_joint_position = n
    msg.joint_position = [float(v) for v in q]
    return msg


class Bench:
    """The driver in a thread on a memq:// DrakeLcm; this side publishes commands and records status."""

    def __init__(self, **cfg):
        self.lcm = DrakeLcm("memq://")
        self.status: list = []
        self.lcm.Subscribe("PANDA_STATUS", lambda d: self.status.append(lcmt_panda_status.decode(d)))
        contract = cfg.pop("contract", LcmContract(model="fr3"))
        config = DriverConfig(robot_ip="127.0.0.1", lcm_url="memq://", contract=contract, **cfg)
        self.driver = FrankaDriver(config, self.lcm, pump=False)
        self.thread = run_in_thread(self.driver, timeout_s=60)

    def pump_for(self, seconds, publish=None, period=0.005):
        """This thread alone publishes and handles the DrakeLcm (the driver's status comes via flush)."""
        t0 = time.monotonic()
        while (t := time.monotonic() - t0) < seconds:
            if publish is not None:
                msg = publish(t)
                if msg is not None:   # a message, or its wire bytes (a tagged command)
                    self.lcm.Publish("PANDA_COMMAND", msg if isinstance(msg, bytes) else msg.encode())
            self.driver.flush()
            self.lcm.HandleSubscriptions(0)
            time.sleep(period)

    def q(self):
        return np.asarray(self.status[-1].joint_position)

    def close(self):
        self.driver.stop()
        self.thread.join(15)
        assert not self.thread.is_alive()
        if self.thread.error is not None:
            raise self.thread.error

    def starved(self, trace=None) -> str:
        """Why a fault says nothing of the driver ('' when it may): the robot ended the motion right after
        lost or late control cycles, i.e. this machine stalled the 1 kHz loops (tests/franka_sim/latency.py:
        the VM's CPUs stall 5-12 ms now and then). Evidence: franka-sim's trace (``trace``: an extrapolated
        or late packet among the 6 before the broken limit), else a command success rate below 0.95."""
        import json
        self.driver.stop()
        self.thread.join(15)
        if self.thread.error is None:
            return ""
        why = ""
        if trace is not None and trace.is_file():
            events = json.loads(trace.read_text())
            hit = [i for i, e in enumerate(events) if e.get("violation")]
            if hit:
                before = events[max(0, hit[0] - 6):hit[0] + 1]
                if any(e["kind"] == "ex" or not e.get("fresh", True) for e in before):
                    why = f"a lost or late packet just before {events[hit[0]]['violation']}"
        if not why and self.status:
            rate = min(s.control_command_success_rate for s in self.status[-20:])
            if rate < 0.95:
                why = f"command success rate {rate:.2f}"
        if not why:
            return ""
        return (f"franka-sim ended the motion after lost control cycles ({why}): this machine stalled the "
                f"1 kHz loops ({self.thread.error}); see tests/franka_sim/latency.py")

    @classmethod
    def start_or_skip(cls, sim, **cfg) -> "Bench":
        """A Bench, or a skip when its start motion already ended after lost control cycles (the same verdict
        as ``starved``, on franka-sim's trace: a clean-clone CI run saw a velocity-discontinuity reflex at a
        0.93 command success rate before the test's own checks began)."""
        from lapclip.systems.hardware.franka_driver import DriverFault
        try:
            return cls(**cfg)
        except DriverFault as e:
            b = cls.__new__(cls)
            b.driver = SimpleNamespace(stop=lambda: None)
            b.thread = SimpleNamespace(join=lambda timeout: None, error=e)
            b.status = []
            why = b.starved(getattr(sim, "trace", None))
            if why:
                pytest.skip(why)
            raise


def can_realtime() -> bool:
    """Whether this process may use SCHED_FIFO (tried on a short-lived thread of its own)."""
    import os
    import threading
    ok = []

    def probe():
        try:
            os.sched_setscheduler(0, os.SCHED_FIFO, os.sched_param(1))
            ok.append(True)
        except OSError:
            pass

    t = threading.Thread(target=probe)
    t.start()
    t.join()
    return bool(ok)


def run_cmd(tmp_path, out, capture):
    import sys
    from pathlib import Path
    exe = Path(sys.executable).with_name("lapclip")
    # The robot PC runs franka-rs's 1 kHz thread real-time (libfranka asks for it); so does this test where
    # the OS lets it, beside franka-sim's own loop (serve.py), on a machine the whole diagram shares.
    rt = ["--driver-rt-priority", "40"] if can_realtime() else []
    return [str(exe), "run", "--scenario", "Hardware", "--operator", "scripted",
            "--set", f"{{hardware: {{lcm_bus: default, cloud_dir: '{capture}'}}, operator: {{max_clips: 1}}}}",
            "--with-driver", "franka", "--robot-ip", "127.0.0.1", "--driver-model", "fr3", "--driver-start-home",
            *rt, "--out", str(out)]


# The whole diagram against franka-sim. With each command a new franka-rs target (feed "direct") they passed 21
# runs of 24; the three others ended in franka-sim's velocity-discontinuity reflex after a late control cycle
# while franka-rs braked onto one stair of the bursty command stream (README, "the real arm"). With the driver's
# default feed (CommandPlayer: the stream replayed as a 1 kHz ramp) 14 of 14 and the Ctrl-C test 3 of 3 passed
# (2026-12-16); later, beside a 2-worker generation or a 2-thread training 13 of 16 and Ctrl-C 3 of 3, idle 5 of
# 6 and Ctrl-C 1 of 2. Each failure began with 3-7 ms without a control packet: this VM's virtual CPUs stall
# (tests/franka_sim/latency.py: a SCHED_FIFO thread on the idle machine wakes up to 5-12 ms late), which no
# priority in the guest prevents. So they run on request and say so (pytest -rs).


def log_commands(log):
    """(times, commanded q, measured q at the same log time, controller phases seen) from a run's log."""
    from lapclip.systems.logger.mcap_log import iter_log
    t, q, meas, phases, moving = [], [], {}, set(), []
    phase = "idle"
    for m in iter_log(log):
        if m.topic == "/panda/command":
            t.append(m.log_time_ns)
            q.append([j.position for j in m.value.joints])
            moving.append(phase in ("approach", "align", "insert", "retract"))
        elif m.topic == "/panda/joint_states":
            meas[m.log_time_ns] = [j.position for j in m.value.joints]
        elif m.topic == "/status/rcm_controller":
            phase = m.value.get("phase")
            phases.add(phase)
    measured = np.asarray([meas.get(k, [np.nan] * 7) for k in t])
    return np.asarray(t) * 1e-9, np.asarray(q), measured, phases, np.asarray(moving)
