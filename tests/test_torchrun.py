"""The shell entry points under torchrun (2 CPU processes, gloo): DDP fine-tuning and sharded
extraction through the real process group; and an MLFLOW_TRACKING_URI from the environment honoured."""
import os
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
import torch

from madri_core import paths, tracking

from .conftest import free_port

TORCHRUN = [str(Path(sys.executable).with_name("torchrun")), "--nproc-per-node", "2", "-m", "madri_core"]


@pytest.mark.e2e
def test_finetune_and_extract_under_torchrun(smoke, tmp_path):
    env = {**os.environ, "MADRI_RESULTS": str(tmp_path)}
    r = subprocess.run(TORCHRUN + ["finetune", "--params", "smoke.yaml", "--data", str(smoke)], env=env,
                       capture_output=True, text=True, timeout=600)
    assert r.returncode == 0, r.stderr[-3000:]
    assert r.stdout.count("val macro-F1") == 1  # rank 0 alone reports
    best = tmp_path / "smoke" / "finetune" / "best.pt"
    ck = torch.load(tmp_path / "smoke" / "finetune" / "last.pt", weights_only=False)
    assert best.exists() and ck["state"]["epoch"] == 2
    r = subprocess.run(TORCHRUN + ["extract", "--params", "smoke.yaml", "--data", str(smoke)], env=env,
                       capture_output=True, text=True, timeout=600)
    assert r.returncode == 0, r.stderr[-3000:]
    files = list((tmp_path / "cache" / "features").glob("*.npz"))
    assert len(files) == 1 and "shard" not in files[0].name  # both shards merged, then removed
    z = np.load(files[0])
    ids = list(z["clip_id"])
    assert len(ids) == len(set(ids)) and f"{len(ids)} clips" in r.stdout
    assert np.isfinite(z["features"]).all() and (np.abs(z["features"]).sum(1) > 0).all()


def test_a_tracking_uri_from_the_environment_is_honoured(tmp_path, monkeypatch):
    import mlflow
    uri = f"sqlite:///{tmp_path / 'shared.db'}"
    monkeypatch.setenv("MLFLOW_TRACKING_URI", uri)
    assert tracking.tracking_uri() == uri
    exp = tracking.setup()
    assert mlflow.get_tracking_uri() == uri and (tmp_path / "shared.db").exists()
    assert not mlflow.get_experiment(exp).artifact_location.startswith(paths.mlflow_artifacts().as_uri())
    monkeypatch.delenv("MLFLOW_TRACKING_URI")
    assert tracking.tracking_uri() == f"sqlite:///{paths.mlflow_db()}"


def _rank(rank: int, port: int, out):
    import time

    import torch.distributed as dist

    from madri_core import cli
    os.environ.update({"MASTER_ADDR": "127.0.0.1", "MASTER_PORT": str(port), "RANK": str(rank), "WORLD_SIZE": "2",
                       "LOCAL_RANK": str(rank)})
    with cli._distributed() as (r, w):
        inside = dist.is_initialized()
        if r == 0:
            time.sleep(2.0)  # rank 0 still evaluating and logging while rank 1 is done
    out.put((r, w, inside, dist.is_initialized(), time.monotonic()))


def test_the_ranks_leave_the_process_group_together_and_destroy_it():
    """A rank that exits with the process group alive can abort in gloo's destructors (SIGABRT, seen in a test run
    of the torchrun test above): each command waits for the other ranks, then destroys the group."""
    import multiprocessing as mp
    ctx = mp.get_context("spawn")
    out = ctx.Queue()
    port = free_port()
    procs = [ctx.Process(target=_rank, args=(r, port, out)) for r in range(2)]
    for p in procs:
        p.start()
    got = sorted(out.get(timeout=120) for _ in procs)
    for p in procs:
        p.join(timeout=60)
    assert [p.exitcode for p in procs] == [0, 0]
    assert [(r, w, inside, after) for r, w, inside, after, _ in got] == [(0, 2, True, False), (1, 2, True, False)]
    assert got[1][4] >= got[0][4] - 1.0  # rank 1 left when rank 0 did, not 2 s before
