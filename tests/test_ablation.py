"""The smoke ablation through papermill, end to end, checked through its files and the MLflow client; a
sweep killed twice resumes to the same numbers, and a failing notebook marks its run FAILED while the sweep
carries on; `runs` compares sweeps; papermill alone reruns a model. Everything here logs to, and reads from,
the PostgreSQL-backed tracking server the session started for the sweep (conftest.py)."""
import json
import os
import shutil
import subprocess
import sys
import time
from pathlib import Path

import pandas as pd
import pytest
from mlflow.tracking import MlflowClient

import torch

from madri_core import finetune as ft
from madri_core import params, paths, tracking
from madri_core import sweep as sweep_runner
from madri_core.notebook import recorded as read_recorded

from .conftest import KILL_SEEDS, WRITER_EXPERIMENT, WRITER_RUNS
from .killer import kill_after

pytestmark = pytest.mark.e2e

CLI = [sys.executable, "-m", "madri_core"]
REQUIRED = ["model", "eval_set", "auroc", "auroc_lo", "auroc_hi", "aupr", "f1_paper", "f1_deploy", "delay_s",
            "false_alarms_per_min", "prevalence", "f1_flag_all", "auroc_clip_time", "auroc_matched", "auroc_matched_clip_time"]


@pytest.fixture(autouse=True)
def _on_the_sweeps_server(sweep, monkeypatch):
    """Every command and client here talks to the tracking server the smoke sweep logged to."""
    assert sweep.tracking_uri, "test_ablation.py's worker runs the sweep (conftest.py)"
    monkeypatch.setenv("MLFLOW_TRACKING_URI", sweep.tracking_uri)


def recorded(nb_name, run="smoke"):
    return read_recorded(paths.recorded(run, nb_name))


def runs_of(parent_name, runs=1):
    """The newest parent run of that name (there must be `runs` of them) and its children by model."""
    client = MlflowClient(tracking.tracking_uri())
    exp = client.get_experiment_by_name(tracking.EXPERIMENT)
    parents = client.search_runs([exp.experiment_id], f"attributes.run_name = '{parent_name}'",
                                 order_by=["attributes.start_time DESC"])
    assert len(parents) == runs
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
    for model in ("vision+sensor", "pixel_baseline", "iforest"):
        k = kids[model]
        assert 0 <= k.data.metrics["paper/auroc"] <= 1 and "full/false_alarms_per_min" in k.data.metrics
        assert "scores.parquet" in [a.path for a in client.list_artifacts(k.info.run_id)]
    assert "reconstruction_grid.png" in [a.path for a in client.list_artifacts(kids["pixel_baseline"].info.run_id)]
    cmp_art = [a.path for a in client.list_artifacts(kids["compare"].info.run_id)]
    assert {"roc.png", "metrics.csv"} <= set(cmp_art)
    assert "paper/auroc/vision-sensor" in kids["compare"].data.metrics
    # artifacts go through the server (proxied) into its artifact root; clients never see that folder
    uri = client.get_run(kids["compare"].info.run_id).info.artifact_uri
    assert uri.startswith("mlflow-artifacts:/") and uri.endswith(f"/{kids['compare'].info.run_id}/artifacts")
    stored = Path(sweep.server_root) / "artifacts" / uri.removeprefix("mlflow-artifacts:/")
    assert (stored / "roc.png").stat().st_size > 10_000


def test_the_mlflow_ui_shows_the_sweep_its_model_runs_their_comparison_and_the_roc_figure(sweep):
    """The server's UI in headless Chromium, as a person clicks through it: the runs table holds the sweep,
    the parent's page names its child runs, the compare view puts the model runs side by side, and the
    compare run's artifacts show roc.png as an image. Screenshots go to results/screenshots/."""
    import json as js

    from PIL import Image
    from selenium.common.exceptions import TimeoutException
    from selenium.webdriver.common.by import By
    from selenium.webdriver.support.ui import WebDriverWait

    from .browser import chromium, screenshot, wait_for_text
    client, parent, kids = runs_of("ablation smoke")
    eid, base = parent.info.experiment_id, sweep.tracking_uri
    shots = paths.results_dir() / "screenshots"
    n_runs = len(client.search_runs([eid], max_results=1000))
    models = [m for m in params.load("smoke.yaml")["models"] if m != "pixel_baseline"][-4:]  # the newest: on the first page
    with chromium() as d:
        d.get(f"{base}/#/experiments/{eid}/runs")
        wait_for_text(d, "ablation smoke", f"{n_runs} matching runs")
        screenshot(d, shots, "mlflow_runs")
        d.get(f"{base}/#/experiments/{eid}/runs/{parent.info.run_id}")
        wait_for_text(d, "Child runs", *(kids[m].info.run_name for m in models))
        screenshot(d, shots, "mlflow_parent_run")
        ids = [kids[m].info.run_id for m in models]
        d.get(f"{base}/#/compare-runs?runs={js.dumps(ids)}&experiments={js.dumps([eid])}")
        # the model runs side by side, with the metrics they logged
        wait_for_text(d, f"Comparing {len(ids)} Runs from 1 Experiment", "Run details",
                      *(kids[m].info.run_name for m in models))
        wait_for_text(d, "paper/f1_paper", "val_loss", scroll=True)  # the end of the (virtualised) metric list
        screenshot(d, shots, "mlflow_compare")
        d.get(f"{base}/#/experiments/{eid}/runs/{kids['compare'].info.run_id}/artifacts")
        wait_for_text(d, "roc.png")
        # the preview: an image of exactly the figure's size, fetched through the server
        cmp_uri = kids["compare"].info.artifact_uri.removeprefix("mlflow-artifacts:/")
        size = Image.open(Path(sweep.server_root) / "artifacts" / cmp_uri / "roc.png").size

        clicked = [0.0]

        def preview(d):  # click the file (again every 5 s, in case the tree was not ready), then look
            shown = [i for i in d.find_elements(By.TAG_NAME, "img")
                     if (i.get_property("naturalWidth"), i.get_property("naturalHeight")) == size]
            if not shown and time.monotonic() - clicked[0] > 5:
                d.find_element(By.XPATH, "//*[text()='roc.png']").click()
                clicked[0] = time.monotonic()
            return shown
        try:
            WebDriverWait(d, 60, poll_frequency=0.5).until(preview)
        except TimeoutException:
            shown = [(i.get_attribute("src")[:40], i.get_property("naturalWidth"), i.get_property("naturalHeight"))
                     for i in d.find_elements(By.TAG_NAME, "img")]
            raise AssertionError(f"roc.png ({size[0]}x{size[1]}) was not shown; the page's images: {shown}") from None
        screenshot(d, shots, "mlflow_roc")
    assert all((shots / f"{n}.png").stat().st_size > 20_000 for n in
               ("mlflow_runs", "mlflow_parent_run", "mlflow_compare", "mlflow_roc"))


def test_the_sweep_and_a_second_client_shared_one_postgresql_backed_server(sweep):
    """While the sweep ran, another process logged 20 runs to the same server: every run of both is in
    PostgreSQL (counted there, not only through MLflow), with its metric history and its artifact."""
    import psycopg
    assert sweep.returncode == 0 and sweep.writer_returncode == 0, sweep.writer_output[-2000:]
    client = MlflowClient(sweep.tracking_uri)
    ids = json.loads(sweep.writer_output.strip().splitlines()[-1])
    exp = client.get_experiment_by_name(WRITER_EXPERIMENT)
    runs = client.search_runs([exp.experiment_id], max_results=100)
    assert sorted(r.info.run_id for r in runs) == sorted(ids) and len(ids) == WRITER_RUNS
    r = client.get_run(ids[7])
    assert r.data.params == {"i": "7"} and [m.value for m in client.get_metric_history(ids[7], "value")] == \
        pytest.approx([7.0, 7.1, 7.2, 7.3, 7.4])
    assert Path(client.download_artifacts(ids[7], "note.txt")).read_text() == "run 7\n"
    sweep_exp = client.get_experiment_by_name(tracking.EXPERIMENT)
    n_sweep = len(client.search_runs([sweep_exp.experiment_id], max_results=1000))
    with psycopg.connect(f"postgresql://postgres@/mlflow?host={Path(sweep.server_root) / 'pgdata'}") as db:
        counts = dict(db.execute("SELECT e.name, count(*) FROM runs r JOIN experiments e "
                                 "ON r.experiment_id = e.experiment_id GROUP BY e.name").fetchall())
        steps = db.execute("SELECT count(*) FROM metrics WHERE run_uuid = %s AND key = 'value'", (ids[7],)).fetchone()
    assert counts[WRITER_EXPERIMENT] == WRITER_RUNS and counts[tracking.EXPERIMENT] == n_sweep >= 13
    assert steps == (5,)


# the killed sweep's kills in turn, each a seeded moment after the condition that puts it in its stage(s)
KILLS = (("fine-tuning", lambda out: paths.checkpoint("smoke_fail", "last").exists(), (0.0, 0.2)),
         ("extraction or detectors", lambda out: "finished finetune" in out, (0.0, 12.0)))


def test_a_killed_sweep_resumes_as_if_never_killed_and_carries_on_past_a_failing_notebook(sweep, smoke, tmp_path):
    """`smoke_fail` (vision, and vision+sensor with an impossible bottleneck) from scratch, SIGKILLed with its
    kernels in fine-tuning (its second epoch), then again in the extraction or the detectors (by the seed:
    `MADRI_KILL_SEEDS`), then run to the end. It gives the smoke sweep's weights, features and vision
    scores exactly; the failing notebook is marked FAILED, keeps its error, and the sweep carries on; each
    killed sweep's MLflow runs are marked KILLED by the next."""
    assert sweep.returncode == 0, sweep.stderr[-2000:]
    f = tmp_path / "smoke_fail.yaml"
    f.write_text("extends: smoke.yaml\nmodels: [vision, vision+sensor]\nae_multi_bottleneck: 0\n")
    cmd = CLI + ["ablate", "--params", str(f), "--data", str(smoke)]
    for i, (stage, when, delay) in enumerate(KILLS):
        k = kill_after(cmd, when=when, delay=delay, seed=KILL_SEEDS[0] + i)
        assert k.killed and "finished compare" not in k.output, k.output[-2000:]
        done = [s for s in ("finetune", "extract") if f"finished {s}" in k.output]
        print(f"killed in {stage}: {k.after_s:.1f} s in, {k.delay_s:.2f} s after its condition; finished: {done}")
        assert ("finetune" in done) == bool(i)
        if i:
            assert "took over the lock of pid" in k.output and "KILLED" in k.output  # the run before, noticed
            # the run before was killed inside fine-tuning: this one went on from its saved epoch
            assert "resuming from" in paths.executed_notebook("smoke_fail", "01_finetune_action_recognition.ipynb").read_text()
    r = subprocess.run(cmd, capture_output=True, text=True)
    assert r.returncode == 1, r.stdout[-2000:] + r.stderr[-2000:]
    assert "took over the lock of pid" in r.stderr and "KILLED" in r.stdout  # the killed run, noticed
    # the failing notebook: marked, its error kept, nothing recorded, the rest compared
    assert "FAILED vision+sensor" in r.stdout and "1 failed: vision+sensor" in r.stdout
    run = paths.run_dir("smoke_fail")
    assert "must be positive" in (run / "03_train_autoencoder_vision+sensor.ipynb").read_text()
    assert not paths.recorded("smoke_fail", "03_train_autoencoder_vision+sensor.ipynb").exists()
    assert recorded("03_train_autoencoder_vision.ipynb", "smoke_fail")["model"] == "vision"
    m = pd.read_csv(run / "metrics.csv")
    assert set(m.model) == {"vision"}
    client, parent, kids = runs_of("ablation smoke_fail", runs=len(KILLS) + 1)
    assert parent.info.status == "FAILED" and kids["vision+sensor"].info.status == "FAILED"
    assert kids["vision"].info.status == "FINISHED" and kids["compare"].info.status == "FINISHED"
    exp = client.get_experiment_by_name(tracking.EXPERIMENT).experiment_id
    killed = client.search_runs([exp], "attributes.run_name = 'ablation smoke_fail'",
                                order_by=["attributes.start_time ASC"])[:len(KILLS)]
    for old in killed:
        assert old.info.status == "KILLED"
        killed_kids = client.search_runs([exp], f"tags.mlflow.parentRunId = '{old.info.run_id}'")
        assert killed_kids and {c.info.status for c in killed_kids} <= {"KILLED", "FINISHED", "FAILED"}
    # as if never killed: the smoke sweep's fine-tuned weights, features, scores and metrics
    a, b = (ft.load_checkpoint(c)["model"] for c in (paths.checkpoint("smoke_fail"), paths.checkpoint("smoke")))
    assert a.keys() == b.keys() and all(torch.equal(a[k], b[k]) for k in a)
    pd.testing.assert_frame_equal(pd.read_parquet(paths.scores_file("smoke_fail", "vision")),
                                  pd.read_parquet(paths.scores_file("smoke", "vision")))
    want = pd.read_csv(paths.metrics_csv("smoke"))
    pd.testing.assert_frame_equal(m.reset_index(drop=True), want[want.model == "vision"].reset_index(drop=True))


def test_runs_prints_the_last_sweeps_side_by_side_with_their_parameter_differences(sweep, smoke, tmp_path):
    """After the smoke sweep and the failing one: both, newest first, their models' matched AUROC (the
    failed model shows none) and the parameters that differ. Run once more so the failing sweep exists."""
    if not paths.metrics_csv("smoke_fail").exists():
        test_a_killed_sweep_resumes_as_if_never_killed_and_carries_on_past_a_failing_notebook(sweep, smoke, tmp_path)
    r = subprocess.run(CLI + ["runs", "--last", "2"], capture_output=True, text=True)
    assert r.returncode == 0, r.stderr[-2000:]
    table, _, differ = r.stdout.split("\n", 1)[1].partition("parameters that differ:")
    cols = table.splitlines()[0]
    assert cols.index("smoke_fail") < cols.index("smoke ")  # newest first
    m = pd.read_csv(paths.metrics_csv("smoke"))
    want = m[(m.kind == "all") & (m.eval_set == "full")].set_index("model").auroc_matched
    rows = {line.split()[0]: line.split()[1:] for line in table.splitlines()[1:] if line.strip()}
    assert rows["vision+sensor"][0] == "-"  # failed in smoke_fail: no metric
    assert float(rows["vision"][1]) == pytest.approx(want["vision"], abs=6e-4)
    assert float(rows["iforest"][1]) == pytest.approx(want["iforest"], abs=6e-4) and rows["iforest"][0] == "-"
    assert "ae_multi_bottleneck" in differ and "models" in differ and "crop" not in differ
    r = subprocess.run(CLI + ["runs", "--name", "nothing_like_this"], capture_output=True, text=True)
    assert r.returncode == 2 and "no ablation run named 'nothing_like_this'" in r.stderr


def test_papermill_alone_reruns_models_from_the_root_and_from_notebooks_with_f_and_p(sweep, smoke, tmp_path):
    """What the shell loop in docs/cli.md does: papermill's CLI on notebook 03 outside the sweep, from the
    repository root and from notebooks/, the parameters from a -f YAML file and -p; same seed, same
    features -> the sweep's numbers."""
    assert sweep.returncode == 0
    shutil.copytree(paths.finetune_dir("smoke"), paths.finetune_dir("smoke_pm"), dirs_exist_ok=True)
    (tmp_path / "nb.yaml").write_text(f"params_file: smoke.yaml\noverrides: {{data_dir: '{smoke}', name: smoke_pm}}\n")
    threads = sweep_runner.thread_share(params.load("smoke.yaml")["sweep_workers"])  # as the sweep's kernels
    env = {**os.environ, **{k: threads for k in sweep_runner.THREAD_VARS}}
    want = pd.read_csv(paths.metrics_csv("smoke"))
    for cwd, notebook, model in ((paths.ROOT, "notebooks/03_train_autoencoder.ipynb", "vision+sensor"),
                                 (paths.NOTEBOOKS, "03_train_autoencoder.ipynb", "torque_rule")):
        r = subprocess.run([sys.executable, "-m", "papermill", "--no-progress-bar", notebook, str(tmp_path / f"{model}.ipynb"),
                            "-f", str(tmp_path / "nb.yaml"), "-p", "model", model],
                           cwd=cwd, capture_output=True, text=True, env=env)
        assert r.returncode == 0, f"{cwd}: {r.stderr[-3000:]}"
        got = pd.read_csv(paths.model_metrics("smoke_pm", model))
        ref = want[want.model == model].reset_index(drop=True)
        pd.testing.assert_frame_equal(got[ref.columns].reset_index(drop=True), ref)


def test_the_sweep_on_a_local_dask_cluster_writes_the_serial_sweeps_metrics(sweep, smoke, tmp_path):
    """`ablate --executor local:2`: the detector notebooks run on two worker processes side by side, before the
    comparison; its models' metrics are the serial smoke sweep's (at its kernels' threads), and each stage says
    where it ran. A notebook that fails (vision+sensor with an impossible bottleneck) is marked FAILED in
    MLflow, the others go on, and the exit code says so, as in the serial sweep (the killed sweep's test)."""
    assert sweep.returncode == 0, sweep.stderr[-2000:]
    stages = ["vision", "vision+sensor", "phase_mass", "compare"]  # on the smoke sweep's features (its checkpoint)
    name = "smoke_exec_local"
    pfile = tmp_path / f"{name}.yaml"
    pfile.write_text("extends: smoke.yaml\nae_multi_bottleneck: 0\n")
    shutil.copytree(paths.finetune_dir("smoke"), paths.finetune_dir(name))
    threads = sweep_runner.thread_share(params.load("smoke.yaml")["sweep_workers"])  # as the smoke sweep's kernels
    r = subprocess.run([*CLI, "ablate", "--params", str(pfile), "--data", str(smoke), "--only", *stages,
                        "--threads", threads, "--executor", "local:2"], capture_output=True, text=True, cwd=paths.ROOT)
    assert r.returncode == 1, r.stdout[-3000:] + r.stderr[-3000:]
    assert "executor local" in r.stdout and "1 failed: vision+sensor" in r.stdout
    local = pd.read_csv(paths.metrics_csv(name))
    assert set(local.model) == {"vision", "phase_mass"}
    want = pd.read_csv(paths.metrics_csv("smoke"))
    pd.testing.assert_frame_equal(local.reset_index(drop=True),
                                  want[want.model.isin(["vision", "phase_mass"])].reset_index(drop=True))
    timings = pd.read_csv(paths.run_dir(name) / "timings.csv").set_index("stage")
    assert set(timings.index) == set(stages) and timings.host.notna().all()
    assert timings.status.to_dict() == {s: "FAILED" if s == "vision+sensor" else "FINISHED" for s in stages}
    _, parent, kids = runs_of("ablation smoke_exec_local")
    assert parent.info.status == "FAILED" and kids["vision+sensor"].info.status == "FAILED"
    assert {kids[s].info.status for s in ("vision", "phase_mass", "compare")} == {"FINISHED"}
