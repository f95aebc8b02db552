"""MLflow: an absolute tracking URI (a SQLite database under results/ unless MLFLOW_TRACKING_URI is
set, e.g. a shared server with a PostgreSQL backend) and one experiment for the project."""
from __future__ import annotations

import os
from contextlib import contextmanager

from . import paths

EXPERIMENT = "madri"


def default_uri() -> str:
    return f"sqlite:///{paths.mlflow_db()}"


def tracking_uri() -> str:
    return os.environ.get("MLFLOW_TRACKING_URI") or default_uri()


def setup() -> str:
    """Point MLflow at the project's store; returns the experiment id (artifacts under results/mlartifacts
    for a local store, whatever the working directory)."""
    import mlflow
    paths.results_dir().mkdir(parents=True, exist_ok=True)
    uri = tracking_uri()
    mlflow.set_tracking_uri(uri)  # (MLflow also exports it as MLFLOW_TRACKING_URI to child processes)
    exp = mlflow.get_experiment_by_name(EXPERIMENT)
    if exp is None:
        # the project's own store keeps artifacts beside it; a server decides for itself
        loc = paths.mlflow_artifacts().as_uri() if uri == default_uri() else None
        exp_id = mlflow.create_experiment(EXPERIMENT, artifact_location=loc)
    else:
        exp_id = exp.experiment_id
    mlflow.set_experiment(experiment_id=exp_id)
    return exp_id


@contextmanager
def run(run_id: str = "", name: str | None = None, tags: dict | None = None):
    """The notebook's MLflow run: the one the sweep created (run_id), or a new one when run by hand.
    An exception marks it FAILED."""
    import mlflow
    setup()
    with mlflow.start_run(run_id=run_id or None, run_name=None if run_id else name, tags=tags) as r:
        yield r


def log_params(params: dict, prefix: str = "") -> None:
    import mlflow
    flat = {f"{prefix}{k}": (str(v)[:500]) for k, v in params.items()}
    mlflow.log_params(flat)
