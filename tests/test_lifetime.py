"""No process outlives the command that started it: a `simulate` killed with SIGKILL (itself only, not its
process group) leaves none of its pool workers behind, a sweep none of its notebook kernels; and a Ctrl-C is never
lost, not even to a garbage-collector callback or while a cluster starts."""
import os
import signal
import subprocess
import sys
import time

import psutil
import pytest


def _cmd(p) -> str:
    try:
        return " ".join(p.cmdline())
    except (psutil.NoSuchProcess, psutil.AccessDenied):
        return ""


def _survivors_of_a_sigkill(argv, ready, tmp_path, env=None, wait_s: float = 120, reap_s: float = 10,
                            sig=signal.SIGKILL):
    """Start `argv` in a session of its own, wait until `ready(its descendants)` holds (at most `wait_s`), SIGKILL
    it alone (not its process group; `sig`: another signal, after which it must exit by itself within a minute)
    and return its descendants still alive `reap_s` later. A command that does not exit fails the test with what
    it printed and where each of its threads stood (SIGABRT: PYTHONFAULTHANDLER's dump). Whatever fails, nothing
    this started (a command line or results folder naming `tmp_path`) is left running."""
    log = tmp_path / "command.log"
    env = {**(os.environ if env is None else env), "PYTHONFAULTHANDLER": "1"}
    # SIGINT as a terminal's Ctrl-C finds it, whatever this suite's launcher did (a background job of a shell
    # without job control inherits it ignored, and Python then leaves it ignored: `CtrlC` respects that)
    default_sigint = (lambda: signal.signal(signal.SIGINT, signal.SIG_DFL)) if sig == signal.SIGINT else None
    with open(log, "wb") as out:
        proc = subprocess.Popen(argv, stdout=out, stderr=subprocess.STDOUT, start_new_session=True, env=env,
                                preexec_fn=default_sigint)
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
        try:
            proc.wait(timeout=30 if sig == signal.SIGKILL else 60)
        except subprocess.TimeoutExpired:
            os.kill(proc.pid, signal.SIGABRT)
            time.sleep(3)
            pytest.fail(f"{argv[2:4]} did not exit within a minute of signal {sig}; its output and threads:\n"
                        + log.read_text(errors="replace")[-12000:])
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


def _default_sigint():
    """Python's own Ctrl-C handler for the test's length (a test worker may run with another)."""
    previous = signal.signal(signal.SIGINT, signal.default_int_handler)
    return lambda: signal.signal(signal.SIGINT, previous)


@pytest.mark.filterwarnings("ignore::pytest.PytestUnraisableExceptionWarning")  # the drop this test provokes
def test_a_ctrl_c_that_a_gc_callback_swallowed_is_raised_again():
    """Python drops what a garbage-collector callback raises (Dask's scheduler runs one in the command's process):
    a Ctrl-C landing there is lost, but inside `CtrlC` it is sent again until it reaches the code."""
    import gc
    from madri_core.lifetime import CtrlC
    armed, landed = [], []

    def callback(phase, info):
        # armed inside CtrlC only: an automatic collection between registering the callback and entering CtrlC
        # (the test's own allocations can trigger one) would otherwise take the Ctrl-C to Python's plain handler
        if phase == "start" and armed and not landed:
            landed.append(True)
            os.kill(os.getpid(), signal.SIGINT)  # handled here, inside the callback: the exception is dropped

    restore = _default_sigint()
    gc.callbacks.append(callback)
    try:
        with pytest.raises(KeyboardInterrupt):
            with CtrlC(period_s=0.1):
                armed.append(True)
                gc.collect()
                assert landed
                deadline = time.time() + 5
                while time.time() < deadline:  # without the repeat, nothing interrupts this
                    time.sleep(0.01)
    finally:
        gc.callbacks.remove(callback)
        assert signal.getsignal(signal.SIGINT) is signal.default_int_handler  # CtrlC put the handler back
        restore()


def test_a_ctrl_c_while_workers_start_waits_for_them_and_is_not_lost():
    """Inside `deferred()` (a cluster starting) Ctrl-C is noted, the block finishes, then KeyboardInterrupt."""
    from madri_core.lifetime import CtrlC
    restore = _default_sigint()
    steps = []
    try:
        with pytest.raises(KeyboardInterrupt):
            with CtrlC(period_s=0.1) as ctrl_c:
                with ctrl_c.deferred():
                    os.kill(os.getpid(), signal.SIGINT)
                    time.sleep(0.3)
                    steps.append("started")
                steps.append("never")
    finally:
        restore()
    assert steps == ["started"]


def test_a_dask_executor_that_cannot_close_its_client_still_closes_its_cluster_within_its_time(capsys):
    """The clean-up after a Ctrl-C: each part gets `Dask.CLOSE_S` seconds; a client whose close times out is said so
    on stderr, and the cluster this command started is still closed."""
    from madri_core.executor import Dask

    class Part:
        def __init__(self, fails):
            self.fails, self.timeouts = fails, []

        def close(self, timeout=None):
            self.timeouts.append(timeout)
            if self.fails:
                raise TimeoutError("the scheduler did not answer")

    ex = Dask.__new__(Dask)  # its parts only: no cluster started
    ex.client, ex.cluster = Part(fails=True), Part(fails=False)
    ex.close()
    assert ex.client.timeouts == ex.cluster.timeouts == [Dask.CLOSE_S]
    assert "Dask client did not close within 20 s (TimeoutError" in capsys.readouterr().err
