"""The operator's page in a real headless browser (Debian chromium + chromedriver, Selenium), over whole runs:

(a) one clip through the page: target review (adjust, approve), plan review (approved with the keyboard),
    MOVING, at target (close), the retraction's review, MOVING, done; the state word checked at each step and
    every decision in the log carrying the page that made it;
(b) STOP during the motion: the page says STOPPED; from the run's MCAP log the arm's joint speed is about
    zero within 50 ms of simulation time after the press, and no later command moves it;
(c) two pages: the first controls, the second is read-only and its clicks are refused with the reason.

Skips (with the reason) when chromium, chromedriver or selenium is missing, and (b) while the run has no
STOP path. LAPCLIP_UPDATE_FIGURES=1 writes the screenshots to docs/figures/operator_*.png.
"""

from __future__ import annotations

import os
import shutil
import threading
import time
from pathlib import Path

import numpy as np
import pytest
from browser_support import BROWSER_MARKS, headless_chrome

pytestmark = BROWSER_MARKS
FIGURES = Path(__file__).resolve().parent.parent / "docs" / "figures"
ENDED = ("done", "aborted", "fault", "ended")


def _browser(size="1280,800"):
    return headless_chrome(size)


class Person:
    """The operator at the page (a thread of its own; the diagram runs on the test's thread)."""

    def __init__(self, url: str, shots: Path, steps):
        self.url, self.shots, self.steps = url, shots, steps
        self.seen: list[str] = []         # every distinct state word the page showed, in order
        self.log: list[str] = []
        self.error = None
        self.run_over = threading.Event()
        self.thread = threading.Thread(target=self._main, daemon=True)

    def text(self, driver, element_id: str) -> str:
        return driver.execute_script(f"return document.getElementById('{element_id}').textContent") or ""

    def wait(self, driver, predicate, what: str, timeout: float = 90.0):
        deadline = time.time() + timeout
        while time.time() < deadline:
            # Every state word the page showed (the page keeps them: a short motion is not missed between polls).
            self.seen = driver.execute_script("return window.lapclipSeen.slice()")
            if predicate():
                # (again: the state may have changed between the read above and the predicate's)
                self.seen = driver.execute_script("return window.lapclipSeen.slice()")
                return
            if (self.run_over.is_set() and self.seen[-1] in ENDED) or "FAILED verification" in self.text(
                    driver, "question"):
                break  # (what it waits for cannot come)
            time.sleep(0.05)
        raise AssertionError(f"timed out waiting for {what}; states seen: {self.seen}; "
                             f"question: {self.text(driver, 'question')!r}; last: {self.text(driver, 'last-click')!r}")

    def state_is(self, driver, word: str, timeout: float = 90.0) -> None:
        self.wait(driver, lambda: self.text(driver, "state") == word, f"state {word!r}", timeout)

    def showed(self, driver, word: str, timeout: float = 90.0) -> None:
        """Waits until the page has shown ``word`` since the last look (a short motion at the test's rate may be
        over before the next poll: ``window.lapclipSeen`` keeps it)."""
        mark = len(self.seen)
        self.wait(driver, lambda: word in self.seen[mark:], f"state {word!r} shown", timeout)

    def button(self, driver, action: str, mm: str | None = None):
        from selenium.webdriver.common.by import By

        css = f"#buttons button[data-action='{action}']" + (f"[data-mm='{mm}']" if mm else "")
        return driver.find_element(By.CSS_SELECTOR, css)

    def click(self, driver, action: str, mm: str | None = None) -> None:
        self.wait(driver, lambda: self.button(driver, action, mm).is_enabled(), f"button {action} enabled")
        self.button(driver, action, mm).click()
        self.log.append(action)

    def key(self, driver, keys: str) -> None:
        from selenium.webdriver.common.action_chains import ActionChains

        ActionChains(driver).send_keys(keys).perform()
        self.log.append(f"key {keys!r}")

    def shot(self, driver, name: str) -> None:
        time.sleep(0.8)  # the 3D view draws
        driver.save_screenshot(str(self.shots / f"operator_{name}.png"))

    def _main(self):
        driver = _browser()
        try:
            driver.get(self.url)
            self.steps(self, driver)
        except BaseException as e:  # the test's thread reports it
            self.error = e
            if not self.run_over.is_set():  # end the run now (RunProcedure reports it as interrupted)
                import _thread

                _thread.interrupt_main()
        finally:
            driver.quit()


def _run(tmp_path, steps, data: str = "", meshcat_view: bool = True, rate: float = 2.0, limit_s: float = 500.0):
    """Runs OneClip with the operator's page and ``steps(person, driver)`` at the browser; returns
    (report, person, the run's folder)."""
    from lapclip.diagrams.procedure import RunProcedure
    from lapclip.diagrams.scenario import X_WR, LoadScenario
    from lapclip.systems.operator.station.access import start_meshcat
    from lapclip.systems.operator.station.web_operator import WebOperator

    # The limit leaves the person at the page (a browser on a loaded machine) time; a finished run ends at once.
    scenario = LoadScenario(scenario_name="OneClip", data="{operator: {kind: page, port: 0}, "
                                                        f"simulation_duration: {limit_s}" + data + "}")
    meshcat = start_meshcat() if meshcat_view else None
    page = WebOperator(scenario.operator, meshcat=meshcat, p_WR=X_WR(scenario).translation(),
                       limit_s=scenario.simulation_duration)
    person = Person(page.start(), tmp_path, steps)
    person.thread.start()
    try:
        # Faster than wall clock (the test's person answers in well under a second); a person gets rate 1.
        report = RunProcedure(scenario, out_dir=tmp_path / "run", meshcat=meshcat, operator=page, quiet=True,
                              realtime_rate=rate)
        page.station.end(report["status"])
        person.run_over.set()
        person.thread.join(timeout=90)
    finally:
        person.run_over.set()
        page.close(linger_s=0.0)
    if person.error is not None:
        raise AssertionError(f"the person at the page: {person.error!r}; states seen {person.seen}; "
                             f"log {person.log}; report {report['status']}") from person.error
    return report, person, tmp_path / "run"


def _events(run: Path) -> list[dict]:
    from lapclip.systems.logger.reader import iter_log

    return [m.value for m in iter_log(run / "log.mcap", topics=["/operator/events"])]


def _save_figures(tmp_path: Path, names) -> None:
    if os.environ.get("LAPCLIP_UPDATE_FIGURES"):
        for name in names:
            if (tmp_path / f"operator_{name}.png").is_file():
                shutil.copy(tmp_path / f"operator_{name}.png", FIGURES / f"operator_{name}.png")


def _approve_target_and_plan(person: Person, driver, shots: bool = False) -> None:
    """Target review (adjust +1 mm, approve), then each plan review of the clip's motion."""
    person.state_is(driver, "target review")
    person.wait(driver, lambda: "target at" in person.text(driver, "question"), "the target question")
    person.click(driver, "adjust", "1")
    person.wait(driver, lambda: "adjusted +1 mm" in person.text(driver, "last-click"), "the adjustment's result")
    if shots:
        person.shot(driver, "target_review")
    person.click(driver, "approve_target")
    person.wait(driver, lambda: "approved the target" in person.text(driver, "last-click"), "the approval")
    person.state_is(driver, "plan review")
    if shots:
        person.shot(driver, "plan_review")
    person.wait(driver, lambda: person.button(driver, "approve_plan").is_enabled(), "Approve plan enabled")
    person.key(driver, "a")  # the keyboard shortcut approves the plan on the screen


def test_one_clip_through_the_page(tmp_path):
    def steps(person: Person, driver):
        _approve_target_and_plan(person, driver, shots=True)
        person.showed(driver, "MOVING")
        if person.text(driver, "state") == "MOVING":  # (the figure; a loaded machine may be past it already)
            person.shot(driver, "moving")
        # With the last-millimetre check the motion stops at the align waypoint and the corrected insertion is
        # reviewed too.
        person.wait(driver, lambda: person.text(driver, "state") in ("at target", "plan review"), "the target")
        if person.text(driver, "state") == "plan review":
            person.click(driver, "approve_plan")
            person.state_is(driver, "at target")
        assert person.button(driver, "approve_plan").is_enabled() is False
        person.click(driver, "close")
        person.wait(driver, lambda: "retraction" in person.text(driver, "question"), "the retraction's review")
        assert person.text(driver, "state") == "plan review"
        assert not person.button(driver, "skip").is_enabled()  # a retraction is approved or the run ends
        person.click(driver, "approve_plan")
        person.state_is(driver, "done")
        rows = person.text(driver, "clips")
        assert "closed" in rows, rows

    report, person, run = _run(tmp_path, steps)
    _save_figures(tmp_path, ("target_review", "plan_review", "moving"))
    assert report["status"] == "completed", (report["status"], report["clips"][0]["note"], person.seen)
    seen = person.seen
    # Each step, in this order ("planning" between them too where a plan takes longer than the page's 50 ms
    # poll: the clip's motion does, a retraction may not).
    order = ["waiting for capture", "target review", "planning", "plan review", "MOVING", "at target",
             "plan review", "MOVING", "done"]
    it = iter(seen)
    assert all(word in it for word in order), " > ".join(seen)
    events = _events(run)
    decisions = [e for e in events if e.get("type") in ("review_target", "review_plan", "review_retract")]
    assert decisions and all(e.get("by") == "page:1@127.0.0.1" for e in decisions), decisions
    first_approve = next(i for i, e in enumerate(events) if e["type"] == "approve")
    assert any(e["type"] == "review_target" and e["action"] == "adjust" for e in events[:first_approve])


def _stop_path_ready() -> str:
    """'' when the run has the STOP path (StopSource on the controller, the gate's stopped mode), else why not."""
    root = Path(__file__).resolve().parent.parent
    if not (root / "systems" / "operator" / "stop_source.py").is_file():
        return "no StopSource yet (systems/operator/stop_source.py)"
    if "STOPPED" not in (root / "systems" / "operator" / "gate_core.py").read_text():
        return "the gate has no stopped mode yet"
    if not any("attach_stop" in p.read_text() for p in (root / "diagrams").glob("*.py")):
        return "the procedure builder hands no StopSwitch to the operator yet"
    return ""


_STOP_WHEN_MOVING = """
const st = document.getElementById('state');
new MutationObserver(() => {
  if (st.textContent === 'MOVING' && !window.stopClicked) {
    window.stopClicked = true;
    setTimeout(() => document.getElementById('stop').click(), 300);
  }
}).observe(st, {childList: true, characterData: true, subtree: true});
"""


@pytest.mark.skipif(bool(_stop_path_ready()), reason=f"the STOP path is not in this tree: {_stop_path_ready()}")
def test_stop_during_the_motion_holds_the_arm(tmp_path):
    def steps(person: Person, driver):
        # The person's hand on STOP: the page's own button, clicked in the page 0.3 s after it shows MOVING (a
        # WebDriver round trip on a loaded machine can outlast the whole motion).
        driver.execute_script(_STOP_WHEN_MOVING)
        _approve_target_and_plan(person, driver)
        person.wait(driver, lambda: "MOVING" in person.seen, "MOVING")
        person.state_is(driver, "STOPPED", timeout=30)
        person.wait(driver, lambda: person.button(driver, "retract").is_enabled(), "the after-stop question")
        person.shot(driver, "stopped")
        assert "STOP pressed by page:1@127.0.0.1" in person.text(driver, "reason")
        time.sleep(1.0)  # the arm holds while the person decides
        person.key(driver, "X")  # Shift+X: end the procedure, the arm holding
        person.state_is(driver, "aborted", timeout=60)

    # One motion to the target (no stop at the align waypoint), at wall-clock rate: the press lands in it.
    report, person, run = _run(tmp_path, steps, data=", calibration: {final_check: false}", rate=1.0)
    _save_figures(tmp_path, ("stopped",))
    assert report["status"] == "aborted", (report["status"], person.seen, person.log)
    from lapclip.systems.logger.reader import iter_log

    events = _events(run)
    stopped = [e for e in events if e.get("type") == "stopped"]
    assert stopped and stopped[0].get("by") == "page:1@127.0.0.1", stopped
    assert "execute" in stopped[0].get("reason", ""), stopped  # pressed while the arm moved
    ends = [e for e in events if e.get("type") == "after_stop" or (e.get("type") == "done")]
    assert ends and ends[-1].get("outcome") == "aborted"
    # The press, in simulation time: at the earliest one gate period (10 ms) before the gate's "stopped" event
    # (the controller's first "stopped" status, logged at 20 Hz, bounds it too).
    statuses = [(m.log_time_ns * 1e-9, " ".join(str(m.value.get(k, "")) for k in ("status", "mode", "reason")))
                for m in iter_log(run / "log.mcap", topics=["/status/rcm_controller"])]
    t_stop = min([t for t, s in statuses if "stopped" in s] + [stopped[0]["t"] - 0.01])
    v, q_cmd = [], []
    for m in iter_log(run / "log.mcap", topics=["/panda/joint_states", "/panda/command"]):
        t = m.log_time_ns * 1e-9
        if m.topic == "/panda/joint_states":
            v.append((t, np.array([j.velocity for j in m.value.joints])))
        else:
            q_cmd.append((t, np.array([j.position for j in m.value.joints])))
    moving_before = max(np.max(np.abs(x)) for t, x in v if t_stop - 0.2 <= t <= t_stop)
    assert moving_before > 1e-3, f"the arm was not moving at the press ({moving_before:.2e} rad/s)"
    held = [x for t, x in q_cmd if t >= t_stop + 0.05]
    # (the log keeps positions to 1e-5 rad)
    assert held and max(np.max(np.abs(x - held[0])) for x in held) < 2e-5, "a command moved the arm after STOP"
    after = [(round(t, 3), float(np.max(np.abs(x)))) for t, x in v if t >= t_stop + 0.05]
    assert after
    # The command brakes to rest at the acceleration limits (under 30 ms from 0.2 rad/s) and the arm stops with it.
    assert max(s for _, s in after) < 2e-3, f"joint speed after the press + 50 ms is not about zero: {after[:8]}"


def test_two_pages_one_controls_the_other_is_refused(tmp_path):
    def steps(person: Person, driver):
        from selenium.webdriver.common.by import By

        person.state_is(driver, "target review")
        person.wait(driver, lambda: "this page controls (page:1@" in person.text(driver, "role"), "control")
        second = _browser("1000,700")
        try:
            second.get(person.url)
            for _ in range(200):
                role = second.execute_script("return document.getElementById('role').textContent")
                if role.startswith("READ-ONLY"):
                    break
                time.sleep(0.05)
            assert "READ-ONLY: page:1@127.0.0.1 controls" in role, role
            # Its buttons are disabled; a key press (or a scripted click) is refused with the reason.
            approve = second.find_element(By.CSS_SELECTOR, "#buttons button[data-action='approve_target']")
            assert not approve.is_enabled()
            second.execute_script("click('approve_target')")
            for _ in range(200):
                last = second.execute_script("return document.getElementById('last-click').textContent")
                if "read-only" in last:
                    break
                time.sleep(0.05)
            assert "click ignored: this page is read-only (page:1@127.0.0.1 controls)" in last, last
            assert not second.find_element(By.ID, "take-control").is_enabled()
        finally:
            second.quit()
        assert person.text(driver, "state") == "target review"  # nothing happened
        person.click(driver, "abort")
        person.state_is(driver, "aborted", timeout=60)

    report, person, run = _run(tmp_path, steps, meshcat_view=False, limit_s=300.0)
    assert report["status"] == "aborted"
    reviews = [e for e in _events(run) if e.get("type") == "review_target"]
    assert [(e["action"], e.get("by")) for e in reviews] == [("abort", "page:1@127.0.0.1")]
