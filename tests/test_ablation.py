"""The smoke ablation through papermill, end to end, checked through its files and the MLflow client;
a failing notebook marks its run FAILED and the sweep carries on."""
import shutil
import subprocess
import sys

import pandas as pd
import pytest
from mlflow.tracking import MlflowClient

from madri_core import params, paths, tracking
from madri_core.notebook import recorded as read_recorded

pytestmark = pytest.mark.e2e

CLI = [sys.executable, "-m", "madri_core"]
REQUIRED = ["model", "eval_set", "auroc", "auroc_lo", "auroc_hi", "aupr", "f1_paper", "f1_deploy", "delay_s",
            "false_alarms_per_min", "prevalence", "f1_flag_all", "auroc_clip_time", "auroc_matched", "auroc_matched_clip_time"]


def recorded(nb_name, run="smoke"):
    return read_recorded(paths.recorded(run, nb_name))


def runs_of(parent_name):
    client = MlflowClient(tracking.tracking_uri())
    exp = client.get_experiment_by_name(tracking.EXPERIMENT)
    parents = client.search_runs([exp.experiment_id], f"attributes.run_name = '{parent_name}'")
    assert len(parents) == 1
    parent = parents[0]
    children = client.search_runs([exp.experiment_id], f"tags.mlflow.parentRunId = '{parent.info.run_id}'")
    return client, parent, {c.data.tags["model"]: c for c in children}


def test_the_smoke_sweep_writes_every_output_and_prints_the_table(sweep):
    assert sweep.returncode == 0, sweep.stdout[-3000:] + sweep.stderr[-3000:]
    run = paths.run_dir("smoke")
    m = pd.read_csv(run / "metrics.csv")
    assert set(REQUIRED) <= set(m.columns)
    assert set(m.model) == set(params.load("smoke.yaml")["models"]) and set(m.eval_set) == {"paper", "full"}
    main = m[m.kind == "all"]
    assert main.auroc.between(0, 1).all() and (main.auroc_lo <= main.auroc + 1e-9).all()
    full = main[main.eval_set == "full"]
    assert (full.auroc_matched_clip_time == 0.5).all() and full.auroc_matched.between(0, 1).all()  # time alone: 0.5
    assert (main.f1_flag_all == 2 * main.prevalence / (1 + main.prevalence)).all()
    assert "start time" in sweep.stdout and "matched" in sweep.stdout  # the printed table shows the references
    assert (run / "roc.png").stat().st_size > 10_000 and (run / "error_traces.png").exists()
    for nb in ("01_finetune_action_recognition.ipynb", "02_extract_features.ipynb", "03_train_autoencoder_all.ipynb",
               "04_video_reconstruction_baseline.ipynb", "05_compare_models.ipynb"):
        assert (run / nb).exists(), nb
    for model in ("vision", "vision+sensor", "pixel_baseline", "iforest"):
        assert model in sweep.stdout
    assert "0 failed" in sweep.stdout
    # the comparison notebook's recorded values are the table's
    rec = recorded("05_compare_models.ipynb")
    for r in main.itertuples():
        assert rec[f"{r.model}/{r.eval_set}"] == pytest.approx(r.auroc, abs=1e-4)
    ft = recorded("01_finetune_action_recognition.ipynb")
    assert ft["epochs"] >= 1 and ft["train_clips"] > 0 and "random initialisation" in ft["weights_source"]
    assert 0 <= ft["test_macro_f1_online"] <= 1 and (paths.finetune_dir("smoke") / "grammar.json").exists()


def test_mlflow_holds_the_parent_its_children_their_metrics_and_artifacts(sweep):
    assert sweep.returncode == 0
    client, parent, kids = runs_of("ablation smoke")
    assert parent.info.status == "FINISHED" and parent.data.params["crop"] == "56"
    assert set(kids) == {"finetune", "extract", "compare", *params.load("smoke.yaml")["models"]}
    assert all(k.info.status == "FINISHED" for k in kids.values())
    assert "val_macro_f1" in kids["finetune"].data.metrics
    assert len(client.get_metric_history(kids["finetune"].info.run_id, "train_loss")) >= 1
    assert [a.path for a in client.list_artifacts(kids["finetune"].info.run_id, "checkpoint")] == \
        ["checkpoint/best.pt", "checkpoint/grammar.json"]
    ft_metrics = kids["finetune"].data.metrics
    assert all(0 <= ft_metrics[f"{s}_macro_f1_{how}"] <= 1 for s in ("val", "test") for how in ("online", "offline"))
    assert {"confusion.png", "timelines.png"} <= {a.path for a in client.list_artifacts(kids["finetune"].info.run_id)}
    for model in ("vision+sensor", "pixel_baseline", "ocsvm"):
        k = kids[model]
        assert 0 <= k.data.metrics["paper/auroc"] <= 1 and "full/false_alarms_per_min" in k.data.metrics
        assert "scores.parquet" in [a.path for a in client.list_artifacts(k.info.run_id)]
    assert "reconstruction_grid.png" in [a.path for a in client.list_artifacts(kids["pixel_baseline"].info.run_id)]
    cmp_art = [a.path for a in client.list_artifacts(kids["compare"].info.run_id)]
    assert {"roc.png", "metrics.csv"} <= set(cmp_art)
    assert "paper/auroc/vision-sensor" in kids["compare"].data.metrics
    uri = client.get_run(kids["compare"].info.run_id).info.artifact_uri
    assert uri.startswith(paths.mlflow_artifacts().as_uri())  # under results/, wherever the notebook ran


def test_a_failing_notebook_is_marked_failed_and_the_sweep_carries_on(sweep, smoke, tmp_path):
    f = tmp_path / "smoke_fail.yaml"
    f.write_text("extends: smoke.yaml\nmodels: [vision, vision+sensor]\nae_multi_bottleneck: 0\n")
    # the smoke sweep's fine-tuning resumes here at its last epoch: neither the run's name nor a detector's
    # setting is part of the resume identity, so no second network is trained
    shutil.copytree(paths.finetune_dir("smoke"), paths.finetune_dir("smoke_fail"))
    r = subprocess.run(CLI + ["ablate", "--params", str(f), "--data", str(smoke)], capture_output=True, text=True)
    assert r.returncode == 1
    assert "resuming from" in (paths.executed_notebook("smoke_fail", "01_finetune_action_recognition.ipynb")).read_text()
    assert "FAILED vision+sensor" in r.stdout and "1 failed: vision+sensor" in r.stdout
    run = paths.run_dir("smoke_fail")
    nb = (run / "03_train_autoencoder_vision+sensor.ipynb").read_text()
    assert "must be positive" in nb  # the executed notebook shows the error
    assert not paths.recorded("smoke_fail", "03_train_autoencoder_vision+sensor.ipynb").exists()  # nothing recorded
    assert recorded("03_train_autoencoder_vision.ipynb", "smoke_fail")["model"] == "vision"
    m = pd.read_csv(run / "metrics.csv")
    assert set(m.model) == {"vision"}  # the rest finished and was compared
    _, parent, kids = runs_of("ablation smoke_fail")
    assert parent.info.status == "FAILED"
    assert kids["vision+sensor"].info.status == "FAILED"
    assert kids["vision"].info.status == "FINISHED" and kids["compare"].info.status == "FINISHED"
