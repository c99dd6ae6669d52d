"""The operator's screen in a real headless browser (Debian chromium + chromedriver, Selenium): the test
opens the Meshcat page, waits for the cloud and the targets, adjusts, approves the target, approves the
plan and closes the clip, and checks from the gate's events that nothing moved before the approve click.

Skips (with the reason, shown by `make test`'s -rs) when chromium, chromedriver or selenium is missing.
Set LAPCLIP_UPDATE_FIGURES=1 to write the screenshot to docs/figures/operator_ui.png.
"""

import os
import shutil
import threading
import time
from pathlib import Path

from browser_support import BROWSER_MARKS, headless_chrome

pytestmark = BROWSER_MARKS


def _browser():
    return headless_chrome("1000,650")


_LABELS = "return [...document.querySelectorAll('span.property-name')]"


def _status(driver) -> str:
    """The status line's text (read in one script: the line is replaced whenever it changes)."""
    return driver.execute_script(_LABELS + ".map(e => e.textContent).find(t => t.startsWith('Status:')) || ''")


SEEN: list = []  # every distinct status line the person saw (printed when the test fails)
STOP = threading.Event()  # set when the run has ended: the person stops waiting and closes the browser


def _wait(predicate, what: str, timeout: float = 240.0, driver=None):
    deadline = time.time() + timeout
    while time.time() < deadline and not STOP.is_set():
        value = predicate()
        if driver is not None:
            st = _status(driver)
            if not SEEN or SEEN[-1] != st:
                SEEN.append(st)
        if value:
            return value
        time.sleep(0.1)
    raise AssertionError(f"timed out waiting for {what}; statuses seen: {SEEN}")


def _click(driver, label: str) -> None:
    """Click a Meshcat button (through script: the control panel may be collapsed)."""
    found = driver.execute_script(_LABELS + ".filter(e => e.textContent.trim() === arguments[0])"
                                  ".map(e => (e.click(), 1)).length", label)
    assert found == 1, f"no button {label!r} in the page"


def _set_slider(driver, label: str, value: float) -> None:
    from selenium.webdriver.common.by import By

    el = driver.find_element(By.XPATH, f"//span[@class='property-name' and normalize-space(text())='{label}']")
    box = el.find_element(By.XPATH, "./ancestor::li[1]").find_element(By.CSS_SELECTOR, "input")
    driver.execute_script("arguments[0].value = arguments[1]; arguments[0].dispatchEvent(new Event('change'));",
                          box, str(value))


def _operate(url: str, screenshot: Path, log: list) -> None:
    """The person at the screen (runs in a thread; Meshcat itself stays on the simulation's thread)."""
    from lapclip.systems.operator.meshcat_ui import ADJUST_SLIDER

    driver = _browser()
    try:
        driver.get(url)
        _wait(lambda: "target of the duct clip 0" in _status(driver), "the target question", driver=driver)
        _set_slider(driver, ADJUST_SLIDER, 1.5)
        _click(driver, "Apply adjustment")
        log.append("adjust")
        time.sleep(1.0)
        _wait(lambda: "target of the duct clip 0" in _status(driver), "the adjusted target", driver=driver)
        _click(driver, "Approve target")
        log.append("approve target")
        _wait(lambda: "previewed" in _status(driver), "the plan preview", driver=driver)
        time.sleep(1.5)                                        # the arm must keep holding while we look
        driver.execute_script("[...document.querySelectorAll('div')].filter(e => e.textContent === 'Open Controls')"
                              ".forEach(e => e.click())")
        time.sleep(0.5)
        driver.save_screenshot(str(screenshot))
        log.append(f"before approve plan: {_status(driver)}")
        previewed = _status(driver)
        _click(driver, "Approve plan")
        log.append("approve plan")
        # The last-millimetre check stops at the align waypoint and offers the corrected insertion for review.
        _wait(lambda: "jaws are at" in _status(driver) or
              ("previewed" in _status(driver) and _status(driver) != previewed), "the close question", driver=driver)
        if "jaws are at" not in _status(driver):
            _click(driver, "Approve plan")
            log.append("approve corrected insertion")
            _wait(lambda: "jaws are at" in _status(driver), "the close question", driver=driver)
        _click(driver, "Close clip")
        log.append("close")
        _wait(lambda: "previewed" in _status(driver) and "retract" in _status(driver), "the retraction plan",
              driver=driver)
        _click(driver, "Approve plan")
        log.append("approve retraction")
    except BaseException as e:
        log.append(f"error: {e!r}")
    finally:
        driver.quit()


def test_operator_clicks_one_clip_through_the_meshcat_page(tmp_path):
    from pydrake.geometry import StartMeshcat

    from lapclip.diagrams.procedure import RunProcedure
    from lapclip.diagrams.scenario import LoadScenario

    meshcat = StartMeshcat()
    STOP.clear()
    scenario = LoadScenario(scenario_name="OneClip", data="{operator: {kind: meshcat}, simulation_duration: 400, "
                                                        # the page's flow, one plan review per motion
                                                        "calibration: {final_check: false}}")
    screenshot, log = tmp_path / "operator_ui.png", []
    person = threading.Thread(target=_operate, args=(meshcat.web_url(), screenshot, log), daemon=True)
    person.start()
    # Faster than wall clock (the test's "person" answers in well under a second); a person gets rate 1.
    report = RunProcedure(scenario, out_dir=tmp_path / "run", meshcat=meshcat, quiet=True, realtime_rate=4.0)
    STOP.set()                      # the run is over: the person's browser closes either way
    person.join(timeout=60)
    assert not any(entry.startswith("error") for entry in log), log
    assert report["status"] == "completed", (report["status"], report["clips"][0]["note"], log, SEEN)
    clip = report["clips"][0]
    assert clip["status"] == "closed" and clip["lateral_error_mm"] is not None
    assert meshcat.HasPath("/drake/perception/capture_0/cloud")
    assert meshcat.HasPath("/drake/perception/capture_0/targets")
    # From the gate's events in the log: the adjustment came first, and no plan was approved (so nothing
    # moved) before the approve click, which answered the plan's review question.
    from lapclip.systems.logger.mcap_log import iter_log

    events = [m.value for m in iter_log(tmp_path / "run" / "log.mcap", topics=["/operator/events"])]
    kinds = [(e.get("type"), e.get("action")) for e in events]
    assert ("review_target", "adjust") in kinds
    first_approve = next(i for i, k in enumerate(kinds) if k[0] == "approve")
    assert kinds.index(("review_target", "adjust")) < kinds.index(("review_plan", "approve")) < first_approve
    assert all(k != ("review_plan", "approve") for k in kinds[:kinds.index(("review_target", "approve"))])
    assert screenshot.is_file()
    if os.environ.get("LAPCLIP_UPDATE_FIGURES"):
        shutil.copy(screenshot, Path(__file__).resolve().parent.parent / "docs" / "figures" / "operator_ui.png")
