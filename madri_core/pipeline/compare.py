"""Notebook 05: every model's scores -> metrics.csv, roc.png, error traces, KDEs, the table."""
from __future__ import annotations

from dataclasses import dataclass

import pandas as pd

from .. import modalities, paths, tracking
from .data import publish


@dataclass
class CompareResult:
    models: list          # the models with scores
    missing: list         # asked for in `models` but without scores (a failed notebook)
    metrics: pd.DataFrame
    summary: pd.DataFrame  # one row per model x evaluation set
    figures: dict          # file name -> figure


def run(p: dict) -> CompareResult:
    from .. import report
    name = p["name"]
    found = [m for m in p["models"] if paths.scores_file(name, m).exists()]
    if not found:
        raise FileNotFoundError(f"no model scores under {paths.run_dir(name) / 'models'}: run notebooks 03 and 04 first")
    lost = [m for m in p["models"] if m not in found]
    scores = {m: pd.read_parquet(paths.scores_file(name, m)) for m in found}
    metrics = pd.concat([pd.read_csv(paths.model_metrics(name, m)) for m in found], ignore_index=True)
    with paths.atomic_write(paths.metrics_csv(name)) as tmp:
        metrics.to_csv(tmp, index=False)
    figs = {"roc.png": report.roc_figure(scores), "error_traces.png": report.error_traces(scores),
            "kde.png": report.kde_figure(scores)}
    for fname, fig in figs.items():
        publish(fig, paths.figure(name, fname))
    tracking.log_artifact(paths.metrics_csv(name))
    summary = report.summary_table(metrics)
    for _, r in summary.iterrows():
        tracking.log_metrics({f"{r.eval_set}/auroc/{modalities.metric_name(r.model)}": r.auroc})
    return CompareResult(models=found, missing=lost, metrics=metrics, summary=summary, figures=figs)
