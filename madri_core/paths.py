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
