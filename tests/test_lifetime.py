"""No process outlives the command that started it: a `simulate` killed with SIGKILL (itself only, not its
process group) leaves none of its pool workers behind, a sweep none of its notebook kernels."""
import os
import signal
import subprocess
import sys
import time

import psutil


def _cmd(p) -> str:
    try:
        return " ".join(p.cmdline())
    except (psutil.NoSuchProcess, psutil.AccessDenied):
        return ""


def _survivors_of_a_sigkill(argv, ready, tmp_path, env=None, wait_s: float = 120, reap_s: float = 10,
                            sig=signal.SIGKILL):
    """Start `argv` in a session of its own, wait until `ready(its descendants)` holds (at most `wait_s`), SIGKILL
    it alone (not its process group; `sig`: another signal, after which it must exit by itself within a minute)
    and return its descendants still alive `reap_s` later. Whatever fails, nothing this started (a command line or
    results folder naming `tmp_path`) is left running."""
    proc = subprocess.Popen(argv, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL, start_new_session=True, env=env)
    try:
        parent = psutil.Process(proc.pid)
        deadline = time.time() + wait_s
        while time.time() < deadline and not ready(parent.children(recursive=True)) and proc.poll() is None:
            time.sleep(0.2)
        children = parent.children(recursive=True)
        assert ready(children), f"{argv[2:4]} never got as far as the test needs"
        time.sleep(1.0)  # into their work
        children = parent.children(recursive=True)
        os.kill(proc.pid, sig)
        proc.wait(timeout=30 if sig == signal.SIGKILL else 60)
        return psutil.wait_procs(children, timeout=reap_s)[1]
    finally:
        if proc.poll() is None:
            os.killpg(proc.pid, signal.SIGKILL)
        for p in psutil.process_iter():
            try:
                if str(tmp_path) in _cmd(p) or str(tmp_path) in str(p.environ().get("MADRI_RESULTS", "")):
                    p.kill()
            except (psutil.NoSuchProcess, psutil.AccessDenied):
                pass


def test_a_sigkilled_simulate_leaves_no_pool_worker_behind(tmp_path):
    alive = _survivors_of_a_sigkill([sys.executable, "-m", "madri_core", "simulate", "--profile", "smoke", "--workers",
                                     "2", "--out", str(tmp_path / "data")], lambda kids: len(kids) >= 2, tmp_path)
    assert not alive, f"{len(alive)} worker(s) outlived their killed parent: {[p.pid for p in alive]}"


def test_a_sigkilled_sweep_leaves_no_notebook_kernel_behind(smoke, tmp_path):
    """The ablation's notebooks run on kernels the sweep starts; killed with SIGKILL mid-notebook, the sweep takes
    them along (the kernel watches its parent, JPY_PARENT_PID) within seconds."""
    env = {k: v for k, v in os.environ.items() if k != "MLFLOW_TRACKING_URI"}
    env["MADRI_RESULTS"] = str(tmp_path / "results")  # a results folder of its own: the shared smoke run stays whole
    kernel = lambda kids: any("ipykernel" in _cmd(k) for k in kids)  # noqa: E731
    alive = _survivors_of_a_sigkill([sys.executable, "-m", "madri_core", "ablate", "--params", "smoke.yaml", "--data",
                                     str(smoke)], kernel, tmp_path, env=env, wait_s=180, reap_s=15)
    assert not alive, f"{len(alive)} process(es) outlived the killed sweep: {[_cmd(p)[:80] for p in alive]}"


def test_a_sigkilled_study_on_a_local_cluster_leaves_no_dask_worker_behind(smoke, tmp_path):
    """`study --executor local:2`: the Dask workers are processes of the command; SIGKILLed once both work, it
    takes them along (each asked the kernel to die with its parent)."""
    env = {k: v for k, v in os.environ.items() if k != "MLFLOW_TRACKING_URI"}
    env["MADRI_RESULTS"] = str(tmp_path / "results")
    workers = lambda kids: sum("spawn_main" in _cmd(k) for k in kids) >= 2  # noqa: E731
    alive = _survivors_of_a_sigkill([sys.executable, "-m", "madri_core", "study", "--params", "smoke_study.yaml",
                                     "--data", str(smoke), "--executor", "local:2", "--threads", "1", "--quiet"],
                                    workers, tmp_path, env=env, wait_s=120, reap_s=10)
    assert not alive, f"{len(alive)} worker(s) outlived their killed study: {[_cmd(p)[:80] for p in alive]}"


def test_ctrl_c_stops_the_local_cluster_a_study_started_and_leaves_no_process(smoke, tmp_path):
    """Ctrl-C (SIGINT to the command alone) while both Dask workers of `study --executor local:2` work: the command
    stops its cluster and exits by itself, and none of its processes remains."""
    env = {k: v for k, v in os.environ.items() if k != "MLFLOW_TRACKING_URI"}
    env["MADRI_RESULTS"] = str(tmp_path / "results")
    workers = lambda kids: sum("spawn_main" in _cmd(k) for k in kids) >= 2  # noqa: E731
    alive = _survivors_of_a_sigkill([sys.executable, "-m", "madri_core", "study", "--params", "smoke_study.yaml",
                                     "--data", str(smoke), "--executor", "local:2", "--threads", "1", "--quiet"],
                                    workers, tmp_path, env=env, wait_s=120, reap_s=5, sig=signal.SIGINT)
    assert not alive, f"{len(alive)} process(es) outlived the interrupted study: {[_cmd(p)[:80] for p in alive]}"
