"""One smoke dataset for the whole session: the real generator, shrunk (9 short episodes, 96x72)."""
import json
import os
import subprocess
import sys
import tempfile
from pathlib import Path

import pandas as pd
import pytest

from madri_core.sim.dataset import Options, generate_dataset


def pytest_configure(config):
    # no test writes into the repository's results/ (caches, MLflow, executed notebooks)
    os.environ.setdefault("MADRI_RESULTS", tempfile.mkdtemp(prefix="madri-test-results-"))
    os.environ.pop("MLFLOW_TRACKING_URI", None)


@pytest.fixture(scope="session")
def smoke(tmp_path_factory) -> Path:
    root = tmp_path_factory.mktemp("data") / "smoke"
    generate_dataset(root, Options(profile="smoke", seed=0), progress=False)
    return root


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
