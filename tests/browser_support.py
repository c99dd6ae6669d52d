"""What the browser tests share: Debian chromium + chromedriver through Selenium, headless, and the marks that
skip them (with the reason, shown by `make test`'s -rs) where either is missing. Not a test module."""

from __future__ import annotations

import os
import shutil
import tempfile

import pytest

CHROMIUM = shutil.which("chromium") or shutil.which("chromium-browser")
CHROMEDRIVER = shutil.which("chromedriver")
try:
    import selenium  # noqa: F401
    HAVE_SELENIUM = True
except ImportError:
    HAVE_SELENIUM = False

BROWSER_MARKS = [
    pytest.mark.slow,
    pytest.mark.skipif(not (CHROMIUM and CHROMEDRIVER), reason="Debian chromium / chromium-driver not installed "
                       "(make test installs them as root: apt-get install chromium chromium-driver)"),
    pytest.mark.skipif(not HAVE_SELENIUM, reason="selenium not installed (pip install -e '.[test]')"),
]


def _render_scale() -> tuple[str, ...]:
    """A quarter of the device pixels each way (the same CSS layout) unless the figures are being updated: the
    3D view renders in software here (SwiftShader), and at full size its frames kept the renderer, and with it
    every WebDriver command, seconds behind on 2 cores."""
    return () if os.environ.get("LAPCLIP_UPDATE_FIGURES") else ("--force-device-scale-factor=0.25",)


def headless_chrome(size: str = "1280,800"):
    """A headless Chromium driven by chromedriver, with no background traffic (this machine's network is
    closed) and no throttling of a page left in the background, in a fresh profile."""
    from selenium import webdriver
    from selenium.webdriver.chrome.options import Options
    from selenium.webdriver.chrome.service import Service

    options = Options()
    for a in ("--headless=new", "--no-sandbox", "--disable-gpu", "--enable-unsafe-swiftshader",
              "--disable-background-networking", "--disable-component-update", "--disable-sync",
              "--no-first-run", "--disable-renderer-backgrounding", "--disable-background-timer-throttling",
              f"--user-data-dir={tempfile.mkdtemp()}", f"--window-size={size}", *_render_scale()):
        options.add_argument(a)
    options.binary_location = CHROMIUM
    return webdriver.Chrome(service=Service(CHROMEDRIVER), options=options)
