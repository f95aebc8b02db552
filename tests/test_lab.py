"""JupyterLab as a person uses it: `make lab` (on a free port of 127.0.0.1, with a token),
notebook 03 opened in headless Chromium on the project's kernel, Run > Run All Cells, and the metrics table
on the page. The notebook is notebook 03 with its parameters set for the smoke sweep (papermill's
--prepare-only: injected, not executed), as a user would edit its parameters cell."""
import os
import secrets
import signal
import subprocess
import sys
import time

import papermill as pm
import pytest

from madri_core import paths
from madri_core.notebook import KERNEL
from madri_core.server import wait_until_answers

from .browser import SCROLL_TO_END, chromium, screenshot, wait_for_text
from .conftest import free_port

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
    port = free_port()
    token = secrets.token_hex(16)
    log = open(tmp_path / "lab.log", "w")
    # `make lab` itself, on this interpreter's environment (-o: the venv counts as built), with a port, a
    # token and no browser of its own
    proc = subprocess.Popen(["make", "-s", "-o", f"{sys.prefix}/.installed", "lab", f"VENV={sys.prefix}",
                             f"LAB_DIR={nbdir}", f"LAB_ARGS=--ServerApp.ip=127.0.0.1 --ServerApp.port={port} "
                             f"--IdentityProvider.token={token} --no-browser"],
                            cwd=paths.ROOT, stdout=log, stderr=subprocess.STDOUT,
                            env={**os.environ, "JUPYTER_NO_CONFIG": "1"}, start_new_session=True)
    url = f"http://127.0.0.1:{port}"
    try:
        wait_until_answers(f"{url}/api/status?token={token}", proc, 120, "JupyterLab")
    except (RuntimeError, TimeoutError) as e:
        _stop(proc)
        pytest.fail(f"{e}: {(tmp_path / 'lab.log').read_text()[-3000:]}")
    yield url, token
    _stop(proc)


def _metrics_table(d):
    from selenium.common.exceptions import WebDriverException
    from selenium.webdriver.common.by import By
    try:
        d.execute_script(SCROLL_TO_END)
        for t in d.find_elements(By.CSS_SELECTOR, ".jp-OutputArea-output table"):
            if "false_alarms_per_min" in t.text:
                return t
    except WebDriverException:
        pass
    return False


def _stop(proc):
    """SIGTERM to make and JupyterLab (its process group); SIGKILL if they linger."""
    if proc.poll() is None:
        os.killpg(proc.pid, signal.SIGTERM)
        try:
            proc.wait(30)
        except subprocess.TimeoutExpired:
            os.killpg(proc.pid, signal.SIGKILL)
            proc.wait()


def test_notebook_03_runs_all_in_jupyterlab_on_the_projects_kernel_and_shows_the_metrics(lab):
    from selenium.webdriver.common.by import By
    from selenium.webdriver.support.ui import WebDriverWait
    url, token = lab
    shots = paths.results_dir() / "screenshots"
    with chromium() as d:
        d.get(f"{url}/lab/tree/03.ipynb?token={token}")
        wait_for_text(d, "MADRI (.venv)", "Idle", timeout=120)  # the project's kernel, started
        screenshot(d, shots, "lab_opened")
        d.find_element(By.XPATH, "//div[contains(@class,'lm-MenuBar-itemLabel') and text()='Run']").click()
        d.find_element(By.XPATH, "//div[contains(@class,'lm-Menu-itemLabel') and text()='Run All Cells']").click()
        # the metrics table of the held-out participants: the notebook's output, rendered as HTML. JupyterLab
        # renders only the cells in view: keep the notebook scrolled to its end, where the table comes
        table = WebDriverWait(d, 240, poll_frequency=1).until(lambda d: _metrics_table(d))
        assert {"eval_set", "auroc", "f1_deploy", "false_alarms_per_min"} <= set(table.find_element(
            By.TAG_NAME, "thead").text.split()) and "paper" in table.text and "full" in table.text
        assert not d.find_elements(By.CSS_SELECTOR, "[data-mime-type='application/vnd.jupyter.stderr'] .jp-RenderedText, "
                                                    ".jp-OutputArea-output[data-mime-type*='error']")
        d.execute_script("arguments[0].scrollIntoView({block: 'center'})", table)
        time.sleep(1)  # the cells around it rendered
        screenshot(d, shots, "lab_run_all")
    assert (shots / "lab_run_all.png").stat().st_size > 20_000
