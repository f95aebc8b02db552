"""No process outlives the command that started it: a `simulate` killed with SIGKILL (itself only, not its
process group) leaves none of its pool workers behind."""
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
