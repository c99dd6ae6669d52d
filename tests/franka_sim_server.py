"""franka-sim as a pytest fixture: its own venv (.venv-franka-sim, made by `make test`), 127.0.0.1 only.

The server is someone else's implementation of the FCI protocol (an FR3 control box with MuJoCo
physics, zero gravity). When its venv is missing or port 1337 is taken, the tests that need it skip
with the reason printed by `pytest -rs`; they never send traffic off loopback and every wait is bounded.
"""

from __future__ import annotations

import os
import subprocess
import time
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
SIM_PYTHON = Path(os.environ.get("LAPCLIP_FRANKA_SIM_PYTHON", ROOT / ".venv-franka-sim" / "bin" / "python"))
PORT = 1337


def _listening(port: int) -> bool:
    """Whether something listens on TCP ``port`` (read from /proc, without connecting to it)."""
    want = f":{port:04X}"
    for table in ("/proc/net/tcp", "/proc/net/tcp6"):
        try:
            lines = Path(table).read_text().splitlines()[1:]
        except OSError:
            continue
        for line in lines:
            cols = line.split()
            if cols[1].endswith(want) and cols[3] == "0A":   # 0A = LISTEN
                return True
    return False


def skip_reason() -> str:
    """Why franka-sim tests cannot run here ('' when they can)."""
    try:
        import franka  # noqa: F401
    except ImportError:
        return "franka-rs is not installed (pip install -e '.[franka]'; make test does it)"
    if not SIM_PYTHON.is_file():
        return f"no franka-sim venv at {SIM_PYTHON} (make test creates it: make franka-sim)"
    if _listening(PORT):
        return f"TCP port {PORT} is already in use (another franka-sim or robot server?)"
    return ""


class FrankaSim:
    """A running franka-sim server process (``stop()`` ends it)."""

    def __init__(self, workdir: Path, timeout_s: float = 60.0):
        self.log = workdir / "franka_sim.log"
        self.proc = subprocess.Popen([str(SIM_PYTHON), str(ROOT / "tests" / "franka_sim" / "serve.py"), str(workdir)],
                                     stdout=self.log.open("w"), stderr=subprocess.STDOUT)
        t0 = time.monotonic()
        while not _listening(PORT):
            if self.proc.poll() is not None:
                raise RuntimeError(f"franka-sim exited ({self.proc.returncode}): {self.log.read_text()[-500:]}")
            if time.monotonic() - t0 > timeout_s:
                self.stop()
                raise RuntimeError(f"franka-sim did not listen on 127.0.0.1:{PORT} within {timeout_s:g} s")
            time.sleep(0.1)

    def stop(self) -> None:
        if self.proc.poll() is None:
            self.proc.terminate()
            try:
                self.proc.wait(10)
            except subprocess.TimeoutExpired:
                self.proc.kill()
                self.proc.wait(5)


@pytest.fixture
def franka_sim(tmp_path, monkeypatch):
    """A fresh franka-sim per test (the arm at its own home, nothing left from another test)."""
    why = skip_reason()
    if why:
        pytest.skip(why)
    monkeypatch.setenv("FRANKA_REALTIME", "ignore")   # franka-sim is no PREEMPT_RT box
    if not os.environ.get("LAPCLIP_FRANKA_SIM_TRACE"):   # what the server received around a broken limit
        monkeypatch.setenv("LAPCLIP_FRANKA_SIM_TRACE", str(tmp_path / "trace.json"))
    sim = FrankaSim(tmp_path)
    sim.trace = Path(os.environ["LAPCLIP_FRANKA_SIM_TRACE"])
    yield sim
    sim.stop()
