"""Every MLflow call of the package: an absolute tracking URI (a SQLite database under results/ unless
MLFLOW_TRACKING_URI is set, e.g. a shared server with a PostgreSQL backend), one experiment for the
project, the notebook's run as a context, the sweep's parent and child runs, and logging helpers that
log into the active run (and do nothing without one: a stage called outside a run, or on a torchrun
rank other than 0, logs nothing)."""
from __future__ import annotations

import os
from contextlib import contextmanager
from pathlib import Path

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
def run(run_id: str = "", name: str | None = None, tags: dict | None = None, params: dict | None = None):
    """The notebook's MLflow run: the one the sweep created (run_id), or a new one when run by hand;
    `params` are logged on entry. An exception inside marks it FAILED (and is raised)."""
    import mlflow
    setup()
    with mlflow.start_run(run_id=run_id or None, run_name=None if run_id else name, tags=tags) as r:
        if params:
            log_params(params)
        yield r


def active() -> bool:
    import mlflow
    return mlflow.active_run() is not None


def log_params(params: dict, prefix: str = "") -> None:
    import mlflow
    if active():
        mlflow.log_params({f"{prefix}{k}": str(v)[:500] for k, v in params.items()})


def log_metrics(metrics: dict, step: int | None = None) -> None:
    import mlflow
    if active():
        mlflow.log_metrics({k: float(v) for k, v in metrics.items()}, step=step)


def set_tag(key: str, value: str) -> None:
    import mlflow
    if active():
        mlflow.set_tag(key, value)


def log_figure(fig, filename: str) -> None:
    import mlflow
    if active():
        mlflow.log_figure(fig, filename)


def log_artifact(path: Path, folder: str | None = None) -> None:
    import mlflow
    if active():
        mlflow.log_artifact(str(path), folder)


class Sweep:
    """The ablation's (or the study's) runs through the client (no active-run state): one parent, a child
    per notebook or stage."""

    def __init__(self, name: str, params: dict, tags: dict, kind: str = "ablation"):
        from mlflow.tracking import MlflowClient
        self.experiment = setup()
        self.client = MlflowClient(tracking_uri())
        self.parent = self.client.create_run(self.experiment, run_name=f"{kind} {name}", tags=tags).info.run_id
        self.name = name
        for k, v in params.items():
            self.client.log_param(self.parent, k, str(v)[:500])

    def child(self, label: str, stage: str) -> str:
        return self.client.create_run(self.experiment, run_name=f"{label} {self.name}",
                                      tags={"mlflow.parentRunId": self.parent, "madri.stage": stage,
                                            "model": label}).info.run_id

    def task(self, stage_id: str, label: str, tags: dict, metrics: dict, failed: bool) -> str:
        """A finished task of a stage (a detector fit of the study's detect stage): a run under the stage's child
        run, tagged (where it ran), with its metrics, ended."""
        rid = self.client.create_run(self.experiment, run_name=f"{label} {self.name}",
                                     tags={"mlflow.parentRunId": stage_id, "madri.stage": "task", "model": label,
                                           **tags}).info.run_id
        if metrics:
            self.log_metrics(rid, metrics)
        self.end(rid, failed)
        return rid

    def end(self, run_id: str, failed: bool) -> None:
        self.client.set_terminated(run_id, "FAILED" if failed else "FINISHED")

    def log_metric(self, key: str, value: float) -> None:
        self.client.log_metric(self.parent, key, value)

    def log_metrics(self, run_id: str, metrics: dict) -> None:
        """Several metrics into one child run in one call."""
        import time

        from mlflow.entities import Metric
        now = int(time.time() * 1000)
        self.client.log_batch(run_id, metrics=[Metric(k, float(v), now, 0) for k, v in metrics.items()])


def mark_killed(parent_name: str) -> int:
    """Runs a killed sweep (or study) left RUNNING - parents named `parent_name` and their children - marked
    KILLED; returns how many. Called when the next run takes over the dead holder's lock."""
    from mlflow.tracking import MlflowClient
    client = MlflowClient(tracking_uri())
    exp = client.get_experiment_by_name(EXPERIMENT)
    if exp is None:
        return 0
    n = 0
    for parent in client.search_runs([exp.experiment_id], f"attributes.run_name = '{parent_name}' and "
                                     "attributes.status = 'RUNNING'", max_results=1000):
        kids = client.search_runs([exp.experiment_id], f"tags.mlflow.parentRunId = '{parent.info.run_id}' and "
                                  "attributes.status = 'RUNNING'", max_results=1000)
        for r in [*kids, parent]:
            client.set_terminated(r.info.run_id, "KILLED")
            n += 1
    return n


# ---------------------------------------------------------------- comparing sweeps without the UI
def recent_sweeps(last: int = 3, metric: str = "full/auroc_matched", name: str | None = None, kind: str = "ablation"):
    """(table, differing params) of the `last` sweeps (newest first; killed ones left out) in the project's store: one row per
    model, one column per sweep (`<name> <start time>`), the children's `metric`; and the parameters whose
    values differ between those sweeps (a DataFrame: parameter x sweep)."""
    import pandas as pd
    from mlflow.tracking import MlflowClient
    client = MlflowClient(tracking_uri())
    exp = client.get_experiment_by_name(EXPERIMENT)
    if exp is None:
        raise LookupError(f"{tracking_uri()}: no {EXPERIMENT!r} experiment (run a sweep first)")
    where = f"attributes.run_name LIKE '{kind} %'" + (f" and attributes.run_name = '{kind} {name}'" if name else "")
    parents = [r for r in client.search_runs([exp.experiment_id], where, order_by=["attributes.start_time DESC"],
                                             max_results=200)
               if "mlflow.parentRunId" not in r.data.tags and r.info.status != "KILLED"][:last]
    if not parents:
        raise LookupError(f"{tracking_uri()}: no {kind} run" + (f" named {name!r}" if name else ""))
    cols, values = [], {}
    for p in parents:
        when = pd.Timestamp(p.info.start_time, unit="ms").strftime("%Y-%m-%d %H:%M")
        col = f"{p.info.run_name.split(' ', 1)[1]} {when}" + {"FAILED": " (failed)", "RUNNING": " (running)"}.get(
            p.info.status, "")
        cols.append(col)
        kids = client.search_runs([exp.experiment_id], f"tags.mlflow.parentRunId = '{p.info.run_id}'", max_results=500)
        for k in kids:
            if metric in k.data.metrics:
                values.setdefault(k.data.tags.get("model", k.info.run_name), {})[col] = k.data.metrics[metric]
    from .modalities import MODELS
    rank = {m: i for i, m in enumerate(MODELS)}
    table = pd.DataFrame(values).T.reindex(columns=cols)
    table = table.loc[sorted(table.index, key=lambda m: (rank.get(m, len(rank)), m))]
    params = pd.DataFrame({c: p.data.params for c, p in zip(cols, parents)})
    differ = params[params.nunique(axis=1, dropna=False) > 1] if len(parents) > 1 else params.iloc[0:0]
    return table, differ
