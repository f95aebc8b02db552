"""One smoke dataset for the whole session: the real generator, shrunk (12 short episodes, 96x72), made
the hard way - `simulate` SIGKILLed a seeded moment after its first episode is saved, then run again (what
the kill left is checked in test_kill.py) - and one smoke sweep on it."""
import json
import os
import subprocess
import sys
import tempfile
from pathlib import Path

import pandas as pd
import pytest



def pytest_configure(config):
    # no test writes into the repository's results/ (caches, MLflow, executed notebooks)
    os.environ.setdefault("MADRI_RESULTS", tempfile.mkdtemp(prefix="madri-test-results-"))
    os.environ.pop("MLFLOW_TRACKING_URI", None)


KILL_SEEDS = [int(s) for s in os.environ.get("MADRI_KILL_SEEDS", "0").split(",")]


@pytest.fixture(scope="session")
def smoke_generation(tmp_path_factory) -> tuple[Path, dict]:
    """(dataset, what the kill left): episodes finished before it (with their mtimes), the ones it caught
    half-written, whether the dataset or its .partial folder existed."""
    from .killer import kill_after
    root = tmp_path_factory.mktemp("data") / "smoke"
    partial = root.with_name("smoke.partial")
    cmd = [sys.executable, "-m", "madri_core", "simulate", "--profile", "smoke", "--seed", "0", "--out", str(root),
           "--quiet"]
    k = kill_after(cmd, when=lambda _: any(partial.glob("episodes/*/info.json")), delay=(0.0, 6.0), seed=KILL_SEEDS[0])
    state = {"killed": k.killed, "after_s": k.after_s, "out_existed": root.exists(), "partial_existed": partial.exists(),
             "done": {p.parent.name: p.stat().st_mtime_ns for p in partial.glob("episodes/*/info.json")},
             "half_written": sorted(p.name[1:].split(".tmp")[0] for p in partial.glob("episodes/.*.tmp*"))}
    r = subprocess.run(cmd, capture_output=True, text=True)
    assert r.returncode == 0, r.stderr[-3000:]
    return root, state


@pytest.fixture(scope="session")
def smoke(smoke_generation) -> Path:
    return smoke_generation[0]


@pytest.fixture(scope="session")
def sweep(smoke):
    """The smoke ablation (`python -m madri_core ablate`), once: its fine-tuning is the study's fold 0."""
    return subprocess.run([sys.executable, "-m", "madri_core", "ablate", "--params", "smoke.yaml", "--data", str(smoke)],
                          capture_output=True, text=True)


@pytest.fixture(scope="session")
def manifest(smoke) -> pd.DataFrame:
    return pd.read_csv(smoke / "manifest.csv", keep_default_na=False, dtype={"anomaly_type": str})


def episode_info(root: Path, row) -> dict:
    return json.loads((root / Path(row["video"]).parent / "info.json").read_text())


def row_of(manifest: pd.DataFrame, kind: str):
    rows = manifest[manifest["anomaly_type"] == kind]
    assert len(rows), f"the smoke profile has no {kind} episode"
    return rows.iloc[0]
