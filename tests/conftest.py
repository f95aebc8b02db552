"""One smoke dataset for the whole session: the real generator, shrunk (12 short episodes, 96x72), made
the hard way - `simulate` SIGKILLed a seeded moment after its first episode is saved, then run again (what
the kill left is checked in test_kill.py) - and one smoke sweep on it.

`make test` runs the tests on two pytest-xdist workers (`--dist loadgroup`, one group per test file: a
file runs whole on one worker, its module fixtures built once). Each worker has its own results folder (its
MLflow store, caches) and its share of the cores. The dataset is generated once for both (a file lock in the
run's shared temporary folder); the sweep runs once, on the worker that runs test_ablation.py (which checks
its MLflow runs); a worker that only reads it takes a copy of its outputs."""
import json
import os
import shutil
import subprocess
import sys
import tempfile
import time
from dataclasses import dataclass
from pathlib import Path

import pandas as pd
import pytest



WORKER = os.environ.get("PYTEST_XDIST_WORKER")  # gw0, gw1, ... under xdist; None in a plain run
SWEEP_RUNNER = "test_ablation"  # the test file whose worker runs the smoke sweep


CREATED: list = []  # the results folder this session made (removed at its end; a MADRI_RESULTS given is kept)


def pytest_configure(config):
    # no test writes into the repository's results/ (caches, MLflow, executed notebooks)
    if "MADRI_RESULTS" not in os.environ:
        os.environ["MADRI_RESULTS"] = tempfile.mkdtemp(prefix="madri-test-results-")
        CREATED.append(os.environ["MADRI_RESULTS"])
    base = os.environ["MADRI_RESULTS"]
    if WORKER:  # the controller's folder, inherited: one folder per worker inside it
        os.environ["MADRI_RESULTS"] = os.path.join(base, WORKER)
        # each worker its share of the cores (set before torch is imported): two workers whose OpenMP threads
        # each spin on every core run many times slower than either alone (measured: 3 s -> 63 s)
        from madri_core.sweep import THREAD_VARS, thread_share
        share = thread_share(int(os.environ.get("PYTEST_XDIST_WORKER_COUNT", "1")))
        for k in THREAD_VARS:
            os.environ.setdefault(k, share)
    os.environ.pop("MLFLOW_TRACKING_URI", None)


def pytest_unconfigure(config):
    """The session's results folder (~190 MB after a full run) goes with it: every `make test` used to leave one."""
    for d in CREATED:
        shutil.rmtree(d, ignore_errors=True)


@pytest.hookimpl(tryfirst=True)  # before xdist reads the groups
def pytest_collection_modifyitems(config, items):
    """One xdist group per test file (`--dist loadgroup`), handed out in this order (`--no-loadscope-reorder`):
    the sweep's runner first (its sweep takes minutes), then the files that do not read the sweep, then those
    that do, so no worker sits waiting for the sweep while files that need nothing from it are left."""
    global SWEEP_SCHEDULED
    SWEEP_SCHEDULED = any(item.path.stem == SWEEP_RUNNER for item in items)
    reads = {item.path.stem for item in items if "sweep" in getattr(item, "fixturenames", ())}
    rank = {stem: (0 if stem == SWEEP_RUNNER else 2 if stem in reads else 1) for stem in {i.path.stem for i in items}}
    items.sort(key=lambda item: rank[item.path.stem])  # stable: each file's tests keep their order
    for item in items:
        item.add_marker(pytest.mark.xdist_group(item.path.stem))


SWEEP_SCHEDULED = False  # whether this session runs test_ablation.py (then its worker runs the sweep)
CURRENT: list = [None]  # the test being set up (a session fixture's `request.node` is the session)


@pytest.hookimpl(tryfirst=True)
def pytest_runtest_setup(item):
    CURRENT[0] = item


def _shared(tmp_path_factory) -> Path:
    """A folder every worker of this run sees (the parent of the workers' own temporary folders)."""
    base = tmp_path_factory.getbasetemp()
    return base.parent if WORKER else base


KILL_SEEDS = [int(s) for s in os.environ.get("MADRI_KILL_SEEDS", "0").split(",")]


@pytest.fixture(scope="session")
def smoke_generation(tmp_path_factory) -> tuple[Path, dict]:
    """(dataset, what the kill left): episodes finished before it (with their mtimes), the ones it caught
    half-written, whether the dataset or its .partial folder existed. Made by the first worker to ask."""
    from filelock import FileLock

    from madri_core import paths
    shared = _shared(tmp_path_factory)
    root, record = shared / "data" / "smoke", shared / "smoke_generation.json"
    with FileLock(shared / "smoke_generation.lock"):
        if not record.exists():
            state = _generate(root)
            with paths.atomic_write(record) as tmp:
                tmp.write_text(json.dumps(state))
    return root, json.loads(record.read_text())


def _generate(root: Path) -> dict:
    from .killer import kill_after
    partial = root.with_name("smoke.partial")
    cmd = [sys.executable, "-m", "madri_core", "simulate", "--profile", "smoke", "--seed", "0", "--out", str(root),
           "--quiet"]
    k = kill_after(cmd, when=lambda _: any(partial.glob("episodes/*/info.json")), delay=(0.0, 6.0), seed=KILL_SEEDS[0])
    state = {"killed": k.killed, "after_s": k.after_s, "out_existed": root.exists(), "partial_existed": partial.exists(),
             "done": {p.parent.name: p.stat().st_mtime_ns for p in partial.glob("episodes/*/info.json")},
             "half_written": sorted(p.name[1:].split(".tmp")[0] for p in partial.glob("episodes/.*.tmp*"))}
    r = subprocess.run(cmd, capture_output=True, text=True)
    assert r.returncode == 0, r.stderr[-3000:]
    return state


@pytest.fixture(scope="session")
def smoke(smoke_generation) -> Path:
    return smoke_generation[0]


@dataclass
class SweepRun:
    """What the smoke sweep left: its exit status and output; on the worker that ran it, the MLflow server it
    logged to (PostgreSQL-backed, `python -m madri_core mlflow-server`) and the second client's runs."""
    returncode: int
    stdout: str
    stderr: str
    tracking_uri: str = ""  # "" on a worker that only copied the sweep's outputs
    server_root: str = ""
    writer_returncode: int = 0
    writer_output: str = ""


WRITER_EXPERIMENT, WRITER_RUNS = "concurrent writer", 20


@pytest.fixture(scope="session")
def sweep(smoke, tmp_path_factory):
    """The smoke ablation (`python -m madri_core ablate`), once, logged to a shared MLflow tracking server
    started for it exactly as `make mlflow-server` starts one (PostgreSQL backend store, proxied artifacts,
    127.0.0.1), while a second process logs runs to the same server. Its fine-tuning is the study's fold 0.
    Under xdist a worker that does not run test_ablation.py waits for it, then copies its outputs (the run
    folder, the caches) into its own results; its MLflow runs stay on the runner's server."""
    from filelock import FileLock

    from madri_core import paths
    shared = _shared(tmp_path_factory)
    record = shared / "sweep.json"
    runner = not WORKER or not SWEEP_SCHEDULED or CURRENT[0].path.stem == SWEEP_RUNNER
    server = None
    if runner:
        with FileLock(shared / "sweep.lock"):
            if not record.exists():
                root = shared / "mlflow-server"
                server, uri = _start_tracking_server(root)
                env = {**os.environ, "MLFLOW_TRACKING_URI": uri}
                writer = subprocess.Popen([sys.executable, str(Path(__file__).with_name("mlflow_writer.py")),
                                           WRITER_EXPERIMENT, str(WRITER_RUNS)], env=env, stdout=subprocess.PIPE,
                                          stderr=subprocess.STDOUT, text=True)
                r = subprocess.run([sys.executable, "-m", "madri_core", "ablate", "--params", "smoke.yaml", "--data",
                                    str(smoke)], capture_output=True, text=True, env=env)
                w_out, _ = writer.communicate(timeout=600)
                with paths.atomic_write(record) as tmp:
                    tmp.write_text(json.dumps({"returncode": r.returncode, "stdout": r.stdout, "stderr": r.stderr,
                                               "results": str(paths.results_dir()), "tracking_uri": uri,
                                               "server_root": str(root), "writer_returncode": writer.returncode,
                                               "writer_output": w_out}))
    else:
        t0 = time.monotonic()
        while not record.exists():
            if time.monotonic() - t0 > 3600:
                pytest.fail(f"the smoke sweep ({SWEEP_RUNNER}.py's worker) wrote no {record} in an hour")
            time.sleep(1)
    rec = json.loads(record.read_text())
    ran_in = Path(rec.pop("results"))
    if ran_in != paths.results_dir():  # a reader: the sweep's run folder, and each cache entry it lacks
        hidden = shutil.ignore_patterns(".*")  # the other worker's writes in progress (temporary names)
        if not paths.run_dir("smoke").exists():
            shutil.copytree(ran_in / "smoke", paths.run_dir("smoke"), ignore=hidden)
        for entry in ran_in.glob("cache/*/[!.]*"):  # cache/<kind>/<key>
            dest = paths.results_dir() / entry.relative_to(ran_in)
            if not dest.exists():
                dest.parent.mkdir(parents=True, exist_ok=True)
                shutil.copytree(entry, dest, ignore=hidden) if entry.is_dir() else shutil.copy2(entry, dest)
        rec.update(tracking_uri="", server_root="")
    yield SweepRun(**rec)
    if server is not None:
        _stop(server)


def free_port() -> int:
    """A port of 127.0.0.1 nothing listens on now."""
    import socket
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def _start_tracking_server(root: Path) -> tuple[subprocess.Popen, str]:
    """`python -m madri_core mlflow-server` on a free port of 127.0.0.1, once it answers."""
    from madri_core.server import wait_healthy
    port = free_port()
    root.mkdir(parents=True, exist_ok=True)
    log = open(root / "server.log", "w")
    proc = subprocess.Popen([sys.executable, "-m", "madri_core", "mlflow-server", "--root", str(root), "--port", str(port)],
                            stdout=log, stderr=subprocess.STDOUT, start_new_session=True)
    url = f"http://127.0.0.1:{port}"
    try:
        wait_healthy(url, proc, timeout=300)
    except Exception:
        _stop(proc)
        raise RuntimeError(f"the test MLflow server did not start: {(root / 'server.log').read_text()[-3000:]}")
    return proc, url


def _stop(proc: subprocess.Popen) -> None:
    """SIGTERM (the server stops MLflow, then PostgreSQL); the whole group killed if it hangs."""
    import signal
    if proc.poll() is None:
        proc.terminate()
        try:
            proc.wait(60)
        except subprocess.TimeoutExpired:
            os.killpg(proc.pid, signal.SIGKILL)
            proc.wait()


@pytest.fixture(scope="session")
def manifest(smoke) -> pd.DataFrame:
    return pd.read_csv(smoke / "manifest.csv", keep_default_na=False, dtype={"anomaly_type": str})


def episode_info(root: Path, row) -> dict:
    return json.loads((root / Path(row["video"]).parent / "info.json").read_text())


def row_of(manifest: pd.DataFrame, kind: str):
    rows = manifest[manifest["anomaly_type"] == kind]
    assert len(rows), f"the smoke profile has no {kind} episode"
    return rows.iloc[0]
