"""No process outlives the command that started it: a `simulate` killed with SIGKILL (itself only, not its
process group) leaves none of its pool workers behind, a sweep none of its notebook kernels."""
import os
import signal
import subprocess
import sys
import time

import psutil


def test_a_sigkilled_simulate_leaves_no_pool_worker_behind(tmp_path):
    proc = subprocess.Popen([sys.executable, "-m", "madri_core", "simulate", "--profile", "smoke", "--workers", "2",
                             "--out", str(tmp_path / "data")], stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL,
                            start_new_session=True)
    try:
        parent = psutil.Process(proc.pid)
        deadline = time.time() + 120
        while time.time() < deadline and len(parent.children(recursive=True)) < 2 and proc.poll() is None:
            time.sleep(0.2)
        workers = parent.children(recursive=True)
        assert len(workers) >= 2, "simulate started no pool workers"
        time.sleep(1.0)  # into their first episodes
        os.kill(proc.pid, signal.SIGKILL)
        proc.wait(timeout=30)
        _, alive = psutil.wait_procs(workers, timeout=10)
        assert not alive, f"{len(alive)} worker(s) outlived their killed parent: {[p.pid for p in alive]}"
    finally:
        if proc.poll() is None:
            os.killpg(proc.pid, signal.SIGKILL)
        for p in psutil.process_iter():  # nothing of this test left behind, whatever failed
            try:
                if str(tmp_path) in " ".join(p.cmdline()):
                    p.kill()
            except (psutil.NoSuchProcess, psutil.AccessDenied):
                pass


def test_a_sigkilled_sweep_leaves_no_notebook_kernel_behind(smoke, tmp_path):
    """The ablation's notebooks run on kernels the sweep starts; killed with SIGKILL mid-notebook, the sweep takes
    them along (the kernel watches its parent, JPY_PARENT_PID) within seconds."""
    env = {k: v for k, v in os.environ.items() if k != "MLFLOW_TRACKING_URI"}
    env["MADRI_RESULTS"] = str(tmp_path / "results")  # a results folder of its own: the shared smoke run stays whole
    proc = subprocess.Popen([sys.executable, "-m", "madri_core", "ablate", "--params", "smoke.yaml", "--data", str(smoke)],
                            stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL, start_new_session=True, env=env)
    try:
        parent = psutil.Process(proc.pid)
        deadline, kernels = time.time() + 180, []
        while time.time() < deadline and not kernels and proc.poll() is None:
            kernels = [c for c in parent.children(recursive=True) if "ipykernel" in " ".join(c.cmdline())]
            time.sleep(0.2)
        assert kernels, "the sweep started no notebook kernel"
        time.sleep(1.0)  # into the notebook
        children = parent.children(recursive=True)
        os.kill(proc.pid, signal.SIGKILL)
        proc.wait(timeout=30)
        _, alive = psutil.wait_procs(children, timeout=15)
        assert not alive, f"{len(alive)} process(es) outlived the killed sweep: {[' '.join(p.cmdline())[:80] for p in alive]}"
    finally:
        if proc.poll() is None:
            os.killpg(proc.pid, signal.SIGKILL)
        for p in psutil.process_iter():
            try:
                if str(tmp_path) in " ".join(p.cmdline()) or str(tmp_path) in str(p.environ().get("MADRI_RESULTS", "")):
                    p.kill()
            except (psutil.NoSuchProcess, psutil.AccessDenied):
                pass
