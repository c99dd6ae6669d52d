"""Ctrl-C and SIGTERM at any moment of `simulate` and `run` (diagrams/cli/signals.py): a report that says
interrupted and a readable log; `run --with-driver` keeps its LCM inside the process (memq://) and stops its
driver. Subprocesses, bounded in time; the only network use is a receive-only LCM spy on a ttl=0 multicast
URL (nothing leaves this host) and franka-sim on 127.0.0.1."""

import json
import os
import signal
import subprocess
import sys
import threading
import time
from pathlib import Path

import pytest
from franka_sim_server import franka_sim  # noqa: F401 - the fixture

from lapclip.diagrams.cli.signals import Interrupts

LAPCLIP = str(Path(sys.executable).with_name("lapclip"))


def test_interrupts_hold_a_signal_until_armed():
    it = Interrupts()
    previous = signal.getsignal(signal.SIGTERM)
    it.install(hold=True)
    try:
        os.kill(os.getpid(), signal.SIGTERM)
        time.sleep(0.05)
        assert it.pending() and it.received == "SIGTERM"
        with pytest.raises(KeyboardInterrupt):
            it.arm()
        with pytest.raises(KeyboardInterrupt):          # armed: the next one raises at once
            os.kill(os.getpid(), signal.SIGINT)
            time.sleep(0.5)
    finally:
        it.uninstall()
    assert signal.getsignal(signal.SIGTERM) is previous


def _log_is_readable(path):
    from mcap.reader import make_reader
    with open(path, "rb") as f:
        return make_reader(f).get_summary() is not None


@pytest.mark.slow
@pytest.mark.parametrize("sig, after_s", [(signal.SIGTERM, 1.0), (signal.SIGINT, 6.0)])
def test_an_early_signal_to_simulate_gives_a_report_and_a_readable_log(tmp_path, sig, after_s):
    out = tmp_path / "out"
    proc = subprocess.Popen([LAPCLIP, "simulate", "--scenario", "OneClip", "--out", str(out)],
                            stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True)
    time.sleep(after_s)
    proc.send_signal(sig)
    text, _ = proc.communicate(timeout=120)
    assert proc.returncode == 2, text[-2000:]
    report = json.loads((out / "report.json").read_text())
    assert report["status"] == "interrupted"
    assert _log_is_readable(out / "log.mcap")


def _spy(url):
    """A receive-only LCM on ``url`` counting every message, or a skip when this host cannot open it."""
    from pydrake.lcm import DrakeLcm
    try:
        lcm = DrakeLcm(url)
    except RuntimeError as e:
        pytest.skip(f"cannot open a multicast LCM spy here ({str(e).splitlines()[0]})")
    seen = []
    lcm.SubscribeAllChannels(lambda channel, data: seen.append(channel))
    probe = DrakeLcm(url)                              # the spy hears this bus (ttl=0: this host only)
    t0 = time.monotonic()
    while "SPY_PROBE" not in seen and time.monotonic() - t0 < 2.0:   # (after LCM's own LCM_SELF_TEST)
        probe.Publish("SPY_PROBE", b"x")
        lcm.HandleSubscriptions(50)
    if "SPY_PROBE" not in seen:
        pytest.skip(f"an LCM spy on {url} does not hear its own host here")
    del probe
    lcm.HandleSubscriptions(100)
    seen.clear()
    return lcm, seen


@pytest.mark.slow
def test_run_with_driver_stays_in_process_and_stops_its_driver_on_sigterm(franka_sim, tmp_path):  # noqa: F811
    url = "udpm://239.255.76.67:7671?ttl=0"              # the scenario's bus: ttl=0, host-only
    lcm, seen = _spy(url)
    stop = threading.Event()

    def listen():
        while not stop.is_set():
            lcm.HandleSubscriptions(50)
    spy = threading.Thread(target=listen, daemon=True)
    spy.start()
    capture = tmp_path / "capture"
    capture.mkdir()
    out = tmp_path / "run"
    argv = [LAPCLIP, "run", "--scenario", "Hardware", "--operator", "scripted",
            "--set", f"{{lcm_buses: {{franka: {{lcm_url: '{url}'}}}}, hardware: {{cloud_dir: '{capture}'}}, "
                     "operator: {max_clips: 1}}",
            "--with-driver", "franka", "--robot-ip", "127.0.0.1", "--driver-model", "fr3", "--out", str(out)]
    proc = subprocess.Popen(argv, env=dict(os.environ, FRANKA_REALTIME="ignore"), stdout=subprocess.PIPE,
                            stderr=subprocess.STDOUT, text=True)
    lines = []
    try:
        t0 = time.monotonic()
        for line in proc.stdout:
            lines.append(line)
            if line.startswith("driver: connected") or time.monotonic() - t0 > 120:
                break
        time.sleep(0.5)  # the diagram is still starting (a complete run would take longer)
        proc.send_signal(signal.SIGTERM)
        rest, _ = proc.communicate(timeout=60)
    finally:
        if proc.poll() is None:
            proc.kill()
        stop.set()
        spy.join(2)
    text = "".join(lines) + rest
    assert seen == [], f"{len(seen)} messages on {url}: {sorted(set(seen))}"
    assert proc.returncode == 2, text[-2000:]
    assert "LCM memq://" in text
    assert json.loads((out / "report.json").read_text())["status"] == "interrupted"
    driver = json.loads((out / "driver.json").read_text())
    assert driver["fault"] == "" and driver["ticks"] > 0           # stopped by the run, not by a fault
    assert _log_is_readable(out / "log.mcap")
