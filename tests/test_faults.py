"""Faults around a run: a second run on the same results folder, a lock left by a killed run, a disk that
fills up or a folder that cannot be written. Each ends with a clear error and nothing partial under a final
name, and the next run recovers."""
import os
import resource
import shutil
import signal
import subprocess
import sys
import time

import pandas as pd
import pytest

from madri_core import paths

CLI = [sys.executable, "-m", "madri_core"]
HOLD = ("import sys, time\nfrom madri_core import paths\n"
        "with paths.run_lock(sys.argv[1], 'ablate'):\n    print('held', flush=True)\n    time.sleep(120)\n")


def _holder(name):
    proc = subprocess.Popen([sys.executable, "-c", HOLD, name], stdout=subprocess.PIPE, text=True)
    assert proc.stdout.readline().strip() == "held"
    return proc


def test_a_second_sweep_on_the_same_results_stops_naming_the_holder(smoke, tmp_path):
    f = tmp_path / "locked.yaml"
    f.write_text("extends: smoke.yaml\n")
    holder = _holder("locked")
    try:
        t0 = time.perf_counter()
        r = subprocess.run(CLI + ["ablate", "--params", str(f), "--data", str(smoke)], capture_output=True, text=True,
                           timeout=120)
        assert r.returncode == 4, r.stdout[-1000:] + r.stderr[-2000:]
        assert f"pid {holder.pid}" in r.stderr and "in use by ablate" in r.stderr
        assert "Traceback" not in r.stderr and time.perf_counter() - t0 < 60  # stopped before any notebook ran
        assert not paths.executed_notebook("locked", "01_finetune_action_recognition.ipynb").exists()
    finally:
        holder.kill()
        holder.wait()


def test_a_lock_left_by_a_killed_run_is_taken_over_and_said_so(capsys):
    holder = _holder("killed_run")
    holder.send_signal(signal.SIGKILL)
    holder.wait()
    assert str(holder.pid) in (paths.run_dir("killed_run") / ".lock").read_text()  # the dead holder's record stays
    lock = paths.run_dir("killed_run") / ".lock"
    with paths.run_lock("killed_run", "study") as dead:
        assert f'"pid": {os.getpid()}' in lock.read_text() and dead["pid"] == holder.pid and dead["what"] == "ablate"
    assert f"took over the lock of pid {holder.pid}" in capsys.readouterr().err
    assert (paths.run_dir("killed_run") / ".lock").read_text() == ""  # released cleanly: no one's
    with paths.run_lock("killed_run") as dead:  # and free again, silently
        assert dead is None
    assert "took over" not in capsys.readouterr().err


def _limit_file_size(limit):
    def set_limit():
        signal.signal(signal.SIGXFSZ, signal.SIG_IGN)  # a write past the limit fails with EFBIG, as on a full disk
        resource.setrlimit(resource.RLIMIT_FSIZE, (limit, limit))
    return set_limit


def _files(folder):
    return sorted(str(p.relative_to(folder)) for p in folder.rglob("*") if p.is_file())


def test_a_full_disk_stops_with_a_clear_error_nothing_partial_and_the_rerun_recovers(smoke, tmp_path):
    """`prepare` writes the clip-table cache (a few MB); the kernel refuses every byte past 64 kB."""
    results = tmp_path / "results"
    env = {**os.environ, "MADRI_RESULTS": str(results)}
    cmd = CLI + ["prepare", "--params", "smoke.yaml", "--data", str(smoke), "--quiet"]
    r = subprocess.run(cmd, capture_output=True, text=True, env=env, preexec_fn=_limit_file_size(64_000))
    assert r.returncode == 3, r.stdout[-1000:] + r.stderr[-2000:]
    assert "cannot write" in r.stderr and "File too large" in r.stderr and "Traceback" not in r.stderr
    assert str(results / "cache" / "clip_table") in r.stderr  # names where
    assert _files(results) == []  # nothing partial anywhere: the cache folder was written beside and removed
    again = subprocess.run(cmd, capture_output=True, text=True, env=env)
    assert again.returncode == 0, again.stderr[-2000:]
    (cache,) = (results / "cache" / "clip_table").iterdir()
    assert (cache / "done").exists()
    ref = subprocess.run(cmd + ["--out-of-cache"], capture_output=True, text=True, env=env)
    assert ref.returncode == 0 and ref.stdout == again.stdout  # the recovered table reports as one built afresh
    clips = pd.read_parquet(cache / "clips.parquet")
    assert clips.episode.nunique() == len(pd.read_csv(smoke / "manifest.csv"))


def _unshare_ok():
    return shutil.which("unshare") and subprocess.run(["unshare", "-rm", "true"], capture_output=True).returncode == 0


@pytest.mark.skipif(os.geteuid() == 0 and not _unshare_ok(),
                    reason="root ignores file permissions and `unshare -rm` is not permitted here: no way to make a "
                           "folder read-only for this process (the full-disk test covers the same error path)")
def test_a_read_only_results_folder_stops_with_a_clear_error(smoke, tmp_path):
    results = tmp_path / "results"
    results.mkdir()
    inner = [*CLI, "prepare", "--params", "smoke.yaml", "--data", str(smoke), "--quiet"]
    env = {**os.environ, "MADRI_RESULTS": str(results)}
    if _unshare_ok():  # a read-only mount over the results folder, in a namespace of its own
        script = f'mount -t tmpfs -o ro none "{results}" && exec "$@"'
        cmd = ["unshare", "-rm", "sh", "-c", script, "sh", *inner]
    else:
        results.chmod(0o555)
        cmd = inner
    r = subprocess.run(cmd, capture_output=True, text=True, env=env)
    results.chmod(0o755)
    assert r.returncode == 3, r.stdout[-1000:] + r.stderr[-2000:]
    assert "cannot write" in r.stderr and ("Read-only file system" in r.stderr or "Permission denied" in r.stderr)
    assert "Traceback" not in r.stderr and _files(results) == []
