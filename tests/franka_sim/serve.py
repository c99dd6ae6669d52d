"""Starts franka-sim (an FR3 control box over libfranka's FCI protocol) on 127.0.0.1, offline.

Run with the franka-sim venv's python: ``serve.py WORKDIR``. It writes WORKDIR/fr3.xml (franky-sim's
model with its mesh folder made absolute), points FR3_MJCF at it (franka-sim would download the model
otherwise), binds 127.0.0.1 only (the CLI binds 0.0.0.0), enforces the robot's motion limits (so an
unsmooth command is a reflex, as on the robot), prints READY and serves until SIGTERM / SIGINT.
Lost command cycles are counted (control_command_success_rate) but do not abort the motion: on a
2-core test machine without a real-time kernel, shared with the whole diagram, the 1 kHz loop is
sometimes starved, which the real robot PC (PREEMPT_RT, as libfranka asks) does not do.

A control box is a machine of its own; here it shares 2 cores with the diagram (and whatever else runs),
and a starved server loop reads a late command packet as a jump (an acceleration or jerk "discontinuity"
reflex that the client never sent). So the server's threads run under SCHED_FIFO (priority
``LAPCLIP_FRANKA_SIM_RT_PRIORITY``, default 30; 0 turns it off) when the OS allows it, as a control box's
loop has a core to itself; where it does not (no CAP_SYS_NICE) it says so and runs as it is. The
server's physics and network threads share one GIL: at Python's default 5 ms switch interval a command
datagram can wait several 1 ms cycles for it, which the server then reads as lost cycles; 0.2 ms here.
"""

import os
import signal
import sys
from pathlib import Path

import franky_sim


def _realtime() -> None:
    """SCHED_FIFO for this thread and every thread started after it (the server's physics and network)."""
    prio = int(os.environ.get("LAPCLIP_FRANKA_SIM_RT_PRIORITY", "30"))
    if prio <= 0:
        return
    try:
        os.sched_setscheduler(0, os.SCHED_FIFO, os.sched_param(prio))
        print(f"franka-sim: SCHED_FIFO priority {prio}", flush=True)
    except (PermissionError, OSError) as e:
        print(f"franka-sim: no real-time priority ({e}); a loaded machine may starve the 1 kHz loop", flush=True)


_realtime()
sys.setswitchinterval(2e-4)
work = Path(sys.argv[1])
work.mkdir(parents=True, exist_ok=True)
assets = Path(franky_sim.__file__).parent / "assets"
xml = (assets / "fr3.xml").read_text().replace('meshdir="assets"', f'meshdir="{assets / "meshes"}"')
(work / "fr3.xml").write_text(xml)
os.environ["FR3_MJCF"] = str(work / "fr3.xml")

from franka_sim import FrankaSimServer  # noqa: E402 - after FR3_MJCF


def _trace(path: Path) -> None:
    """LAPCLIP_FRANKA_SIM_TRACE=FILE: the last 3,000 received / extrapolated joint commands, written as JSON
    when a command breaks a motion limit (what the client sent at 1 kHz around a reflex)."""
    import collections
    import json
    import time

    from franka_sim.limits.checker import MotionLimitChecker

    events = collections.deque(maxlen=3000)
    absorb, extrapolate = MotionLimitChecker.absorb_command, MotionLimitChecker.extrapolate

    def absorb_command(self, command, joint_positions=None, *, fresh, enforce=False):
        out = absorb(self, command, joint_positions, fresh=fresh, enforce=enforce)
        events.append({"t": time.perf_counter(), "kind": "rx", "id": command.get("message_id"),
                       "q_c": list(command.get("q_c") or []), "fresh": fresh, "rewound": out.rewound,
                       "violation": None if out.violation is None else out.violation.describe()})
        if out.violation is not None:
            path.write_text(json.dumps(list(events)))
        return out

    def extrapolate_(self, message_id):
        out = extrapolate(self, message_id)
        if out is not None:
            events.append({"t": time.perf_counter(), "kind": "ex", "id": message_id,
                           "q_c": list(out[0].get("q_c") or [])})
        return out

    MotionLimitChecker.absorb_command = absorb_command
    MotionLimitChecker.extrapolate = extrapolate_


if os.environ.get("LAPCLIP_FRANKA_SIM_TRACE"):
    _trace(Path(os.environ["LAPCLIP_FRANKA_SIM_TRACE"]))

server = FrankaSimServer(host="127.0.0.1", enable_gripper=False, enforce_motion_limits=True,
                         enforce_comm_constraints=False)


def _bye(*_):
    try:
        server.stop()
    finally:
        os._exit(0)


signal.signal(signal.SIGTERM, _bye)
signal.signal(signal.SIGINT, _bye)
print("READY", flush=True)
server.start()
