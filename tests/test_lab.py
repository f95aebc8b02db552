"""JupyterLab as a person uses it: the server `make lab` starts (same arguments, on a free port of 127.0.0.1),
notebook 03 opened in headless Chromium on the project's kernel, Run > Run All Cells, and the metrics table
on the page. The notebook is notebook 03 with its parameters set for the smoke sweep (papermill's
--prepare-only: injected, not executed), as a user would edit its parameters cell."""
import os
import secrets
import socket
import subprocess
import sys
import time
import urllib.request

import papermill as pm
import pytest

from madri_core import paths
from madri_core.notebook import KERNEL

from .browser import chromium, screenshot, wait_for_text

pytestmark = pytest.mark.e2e


@pytest.fixture
def lab(sweep, smoke, tmp_path):
    """`jupyter lab` on a folder holding notebook 03 prepared for the smoke data; (url, token)."""
    assert sweep.returncode == 0, sweep.stderr[-2000:]
    nbdir = tmp_path / "notebooks"
    nbdir.mkdir()
    pm.execute_notebook(str(paths.notebook_source("03_train_autoencoder.ipynb")), str(nbdir / "03.ipynb"),
                        parameters={"params_file": str(paths.params_file("smoke.yaml")), "model": "all",
                                    "overrides": {"data_dir": str(smoke)}}, prepare_only=True, kernel_name=KERNEL)
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        port = s.getsockname()[1]
    token = secrets.token_hex(16)
    log = open(tmp_path / "lab.log", "w")
    # as `make lab` runs it, plus a port, a token and no browser of its own
    proc = subprocess.Popen([sys.executable, "-m", "jupyter", "lab", f"--notebook-dir={nbdir}",
                             f"--ServerApp.root_dir={nbdir}", "--ServerApp.ip=127.0.0.1", f"--ServerApp.port={port}",
                             f"--IdentityProvider.token={token}", "--no-browser", "--ServerApp.open_browser=False"],
                            stdout=log, stderr=subprocess.STDOUT, env={**os.environ, "JUPYTER_NO_CONFIG": "1"},
                            start_new_session=True)
    url = f"http://127.0.0.1:{port}"
    t0 = time.monotonic()
    while True:
        try:
            with urllib.request.urlopen(f"{url}/api/status?token={token}", timeout=2) as r:
                if r.status == 200:
                    break
        except OSError:
            pass
        if proc.poll() is not None or time.monotonic() - t0 > 120:
            proc.kill()
            pytest.fail(f"JupyterLab did not start: {(tmp_path / 'lab.log').read_text()[-3000:]}")
        time.sleep(0.5)
    yield url, token
    proc.terminate()
    try:
        proc.wait(30)
    except subprocess.TimeoutExpired:
        proc.kill()


def test_notebook_03_runs_all_in_jupyterlab_on_the_projects_kernel_and_shows_the_metrics(lab):
    from selenium.webdriver.common.by import By
    url, token = lab
    shots = paths.results_dir() / "screenshots"
    with chromium() as d:
        d.get(f"{url}/lab/tree/03.ipynb?token={token}")
        wait_for_text(d, "MADRI (.venv)", "Idle", timeout=120)  # the project's kernel, started
        screenshot(d, shots, "lab_opened")
        d.find_element(By.XPATH, "//div[contains(@class,'lm-MenuBar-itemLabel') and text()='Run']").click()
        d.find_element(By.XPATH, "//div[contains(@class,'lm-Menu-itemLabel') and text()='Run All Cells']").click()
        # the metrics table of the held-out participants (the notebook's output, rendered as HTML)
        text = wait_for_text(d, "false_alarms_per_min", "f1_deploy", "auroc_lo", timeout=240)
        assert "Traceback" not in text
        tables = d.find_elements(By.CSS_SELECTOR, ".jp-OutputArea-output table.dataframe")
        assert tables and "paper" in tables[-1].text and "full" in tables[-1].text
        screenshot(d, shots, "lab_run_all")
    assert (shots / "lab_run_all.png").stat().st_size > 20_000
