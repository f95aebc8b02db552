"""Every output location of the project; nothing else builds these paths by hand."""
from __future__ import annotations

import os
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent
NOTEBOOKS = ROOT / "notebooks"
PARAMS = ROOT / "params"


def data_dir() -> Path:
    """Where generated datasets live (`MADRI_DATA` overrides)."""
    return Path(os.environ.get("MADRI_DATA", ROOT / "data")).resolve()


def results_dir() -> Path:
    """Where run outputs live (`MADRI_RESULTS` overrides)."""
    return Path(os.environ.get("MADRI_RESULTS", ROOT / "results")).resolve()


def sim_dataset(profile: str, seed: int = 0) -> Path:
    return data_dir() / f"sim_{profile}_seed{seed}"


def run_dir(name: str) -> Path:
    """results/<params name>/: executed notebooks, figures, tables of one run."""
    return results_dir() / name


def executed_notebook(name: str, notebook: str) -> Path:
    return run_dir(name) / Path(notebook).name


def bench_dir() -> Path:
    return results_dir() / "bench"


def cache_dir(kind: str) -> Path:
    """results/cache/<kind>/: derived data keyed by its inputs (clip tables, features)."""
    return results_dir() / "cache" / kind


def finetune_dir(name: str) -> Path:
    """Checkpoints of the fine-tuned backbone: last.pt (resumable), best.pt (used for extraction)."""
    return run_dir(name) / "finetune"


def model_dir(name: str, model: str) -> Path:
    """One detector's outputs: detector.joblib, scores.parquet, metrics.json."""
    return run_dir(name) / "models" / model


def mlflow_db() -> Path:
    return results_dir() / "mlflow.db"


def mlflow_artifacts() -> Path:
    return results_dir() / "mlartifacts"
