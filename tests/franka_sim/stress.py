"""The driver alone against franka-sim under stress: a bursty, slow command stream (as the diagram sends)
and two SCHED_FIFO CPU hogs that make control cycles late. Not a test (a reflex here is rare either way);
a tool to compare the driver's feeds. Needs root (SCHED_FIFO) and the franka-sim venv (make franka-sim).

    .venv/bin/python tests/franka_sim/stress.py playback|direct SECONDS WORKDIR [HOG_MS (default 1.5)]

Prints (and writes WORKDIR/result.json) whether the motion ended in a fault and the driver's figures;
franka-sim's trace of a broken limit lands in WORKDIR/trace.json (trace_view.py prints it).
"""
import json
import os
import subprocess
import sys
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[2]
sys.path.insert(0, str(ROOT / "tests"))
from drake import lcmt_panda_command, lcmt_panda_status
from franka_sim_server import FrankaSim
from pydrake.lcm import DrakeLcm

from lapclip.models.robot import Q_HOME
from lapclip.systems.hardware.contract import LcmContract
from lapclip.systems.hardware.franka_commands import REFLEX
from lapclip.systems.hardware.franka_driver import DriverConfig, FrankaDriver, run_in_thread

feed, secs, work = sys.argv[1], float(sys.argv[2]), Path(sys.argv[3])
hog_ms = float(sys.argv[4]) if len(sys.argv) > 4 else 1.5
work.mkdir(parents=True, exist_ok=True)
os.environ["FRANKA_REALTIME"] = "ignore"
os.environ["LAPCLIP_FRANKA_SIM_TRACE"] = str(work / "trace.json")
sim = FrankaSim(work)
HOG = r'''
import os, sys, time
cpu, ms, per = int(sys.argv[1]), float(sys.argv[2]), float(sys.argv[3])
os.sched_setaffinity(0, {cpu})
os.sched_setscheduler(0, os.SCHED_FIFO, os.sched_param(60))
while True:
    time.sleep(per)
    t = time.perf_counter()
    while time.perf_counter() - t < ms * 1e-3: pass
'''
hogs = []
try:
    lcm = DrakeLcm("memq://")
    status = []
    lcm.Subscribe("PANDA_STATUS", lambda d: status.append(lcmt_panda_status.decode(d)))
    drv = FrankaDriver(DriverConfig(robot_ip="127.0.0.1", lcm_url="memq://", contract=LcmContract(model="fr3"),
                                    feed=feed, realtime_priority=40, start_at=tuple(Q_HOME)), lcm, pump=False)
    th = run_in_thread(drv, timeout_s=60)
    if hog_ms > 0:
        hogs = [subprocess.Popen([sys.executable, "-c", HOG, str(c), str(hog_ms), str(p)])
                for c, p in ((0, 0.041), (1, 0.053))]
    q0 = np.asarray(Q_HOME, float)
    t0 = time.monotonic(); k = 0; fault = ""
    while time.monotonic() - t0 < secs:
        # a burst: all commands due since the last burst, 1 ms of "diagram time" apart
        due = int((time.monotonic() - t0) / 1e-3)
        while k < due:
            tk = k * 1e-3
            q = q0.copy()
            # slow motion: 0.02-0.05 rad/s sines on joints 1, 2, 4 (periods 8-12 s)
            q[0] += 0.03 * np.sin(2 * np.pi * tk / 9.0)
            q[1] += 0.02 * np.sin(2 * np.pi * tk / 12.0)
            q[3] += 0.04 * np.sin(2 * np.pi * tk / 8.0)
            m = lcmt_panda_command(); m.utime = int(time.time() * 1e6); m.control_mode_expected = 1
            m.num_joint_position = 7; m.joint_position = [float(v) for v in q]
            lcm.Publish("PANDA_COMMAND", m.encode()); k += 1
        drv.flush(); lcm.HandleSubscriptions(0)
        if not th.is_alive():
            break
        time.sleep(0.012)
    drv.stop(); th.join(15)
    fault = str(th.error) if th.error else ""
    modes = [s.robot_mode for s in status]
    res = dict(feed=feed, secs=round(time.monotonic() - t0, 1), fault=fault, reflex=REFLEX in modes,
               min_rate=min(s.control_command_success_rate for s in status[100:]) if len(status) > 100 else None,
               stats=drv.stats.as_dict())
    print(json.dumps(res)); (work / "result.json").write_text(json.dumps(res))
finally:
    for h in hogs: h.kill()
    sim.stop()
    print("sim log tail:", (work / "franka_sim.log").read_text()[-600:])
