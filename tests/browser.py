"""Headless Chromium through Selenium for the tests that look at a page as a person does: Debian's `chromium`
and `chromium-driver` (`.ci/run` installs them when missing). Nothing is downloaded: the driver and the
browser are named explicitly, so Selenium Manager never runs, and Chromium's background connections are off
(this machine's network is closed)."""
from __future__ import annotations

import os
import shutil
import tempfile
from contextlib import contextmanager
from pathlib import Path

import pytest

FLAGS = ["--headless=new", "--no-sandbox", "--disable-gpu", "--disable-dev-shm-usage", "--disable-quic",
         "--no-first-run", "--disable-background-networking", "--disable-component-update", "--disable-sync",
         "--window-size=1500,1000"]


@contextmanager
def chromium():
    """A Selenium driver on a fresh profile; skips (saying why) where Chromium or its driver is not installed."""
    browser, driver_path = shutil.which("chromium"), shutil.which("chromedriver")
    if not browser or not driver_path:
        pytest.skip("Debian's chromium and chromium-driver are not installed (apt-get install chromium "
                    "chromium-driver; .ci/run does it)")
    os.environ.setdefault("SE_AVOID_STATS", "true")
    from selenium import webdriver
    from selenium.webdriver.chrome.service import Service
    opts = webdriver.ChromeOptions()
    opts.binary_location = browser
    with tempfile.TemporaryDirectory(prefix="madri-chromium-") as profile:
        for flag in FLAGS + [f"--user-data-dir={profile}"]:
            opts.add_argument(flag)
        driver = webdriver.Chrome(options=opts, service=Service(executable_path=driver_path))
        try:
            yield driver
        finally:
            driver.quit()


def page_text(driver) -> str:
    from selenium.webdriver.common.by import By
    return driver.find_element(By.TAG_NAME, "body").text


# every scrollable element to its end: pages that render only what is in view (MLflow's compare view,
# JupyterLab's notebook) then render their last sections
SCROLL_TO_END = ("for (const el of document.querySelectorAll('*')) "
                 "{ if (el.scrollHeight > el.clientHeight + 10) el.scrollTop = el.scrollHeight; }")


def wait_for_text(driver, *texts: str, timeout: float = 60.0, scroll: bool = False) -> str:
    """Until every one of `texts` shows in the page (scrolled to its end before each look, with `scroll`); the
    page's text then. A timeout names what is missing."""
    from selenium.common.exceptions import TimeoutException, WebDriverException
    from selenium.webdriver.support.ui import WebDriverWait

    def shown(d):
        try:
            if scroll:
                d.execute_script(SCROLL_TO_END)
            t = page_text(d)
        except WebDriverException:
            return False
        return t if all(x in t for x in texts) else False
    try:
        return WebDriverWait(driver, timeout, poll_frequency=0.5).until(shown)
    except TimeoutException:
        t = page_text(driver)
        raise AssertionError(f"{driver.current_url}: {[x for x in texts if x not in t]} not shown in {timeout:.0f} s; "
                             f"the page shows:\n{t[:1500]}\n...\n{t[-2500:]}") from None


def screenshot(driver, folder: Path, name: str) -> Path:
    folder.mkdir(parents=True, exist_ok=True)
    path = folder / f"{name}.png"
    driver.save_screenshot(str(path))
    return path
