"""The cross-validated study on the smoke dataset (params/smoke_study.yaml: 3 folds of one participant,
2 fine-tuning seeds on fold 0, 2 detector seeds), end to end: folds, the stages' inputs, the pooled
analysis, the claims, resume, MLflow, notebook 06."""
import subprocess
import sys

import pandas as pd
import pytest
from mlflow.tracking import MlflowClient

from madri_core import finetune as ft
from madri_core import grammar, modalities, params, paths, study, tracking
from madri_core.notebook import recorded
from madri_core.pipeline import finetune as ft_stage

pytestmark = pytest.mark.e2e
NAME = "smoke_study"


@pytest.fixture(scope="module")
def run(sweep, smoke):
    """The study in this process, recording what every fine-tuning is handed (clip ids, participants)."""
    assert sweep.returncode == 0, sweep.stdout[-2000:] + sweep.stderr[-2000:]
    seen, current = [], {}
    stage_run, tensors, sequences = ft_stage.run, ft.clip_tensors, grammar.sequences

    def run_stage(q, *a, **k):
        current["q"] = q
        try:
            return stage_run(q, *a, **k)
        finally:
            current.clear()  # the pixel baseline decodes clips too, outside fine-tuning

    def clip_tensors(table, pre, progress=True, desc="decode clips", **kw):
        if current:
            seen.append((current["q"]["name"], tuple(current["q"]["test_participants"]), desc,
                         set(table.clips.participant), list(table.clips.clip_id)))
        return tensors(table, pre, progress, desc, **kw)

    def grammar_sequences(clips):
        seen.append((current["q"]["name"], tuple(current["q"]["test_participants"]), "grammar",
                     set(clips.participant), list(clips.clip_id)))
        return sequences(clips)

    import torch
    threads = torch.get_num_threads()
    with pytest.MonkeyPatch.context() as mp:
        mp.setattr(ft_stage, "run", run_stage)
        mp.setattr(ft, "clip_tensors", clip_tensors)
        mp.setattr(grammar, "sequences", grammar_sequences)
        try:  # one thread a task: what the executors' runs below are compared with
            rc = study.run("smoke_study.yaml", str(smoke), progress=False, threads=1)
        finally:
            torch.set_num_threads(threads)
    p = params.with_overrides(params.load("smoke_study.yaml"), {"data_dir": str(smoke)})
    return rc, seen, p


def test_no_fold_hands_its_test_participants_to_fine_tuning_or_the_task_grammar(run, manifest):
    rc, seen, p = run
    assert rc == 0
    folds = study.plan(p)
    assert [len(f.test) for f in folds] == [1, 1, 1]
    trained = {name for name, *_ in seen}
    # fold 0 with backbone seed 0 took the smoke sweep's fine-tuning; the other three fine-tuned here
    assert trained == {f"{NAME}/fold0_bb1", f"{NAME}/fold1_bb0", f"{NAME}/fold2_bb0"}
    assert (paths.finetune_dir(f"{NAME}/fold0_bb0") / "best.pt").exists()
    for name, test, what, people, ids in seen:
        assert ids, (name, what)
        if what == "decode test clips":
            assert people <= set(test)
        else:  # training clips, validation clips, the grammar's sequences
            assert not people & set(test), (name, what, people, test)
            assert not {i.split("/")[0] for i in ids} & set(manifest[manifest.participant.isin(test)].episode)


def test_the_pooled_analysis_scores_every_anomalous_video_once_beside_its_references(run, manifest):
    rc, _, p = run
    folder = paths.run_dir(NAME)
    scores = pd.read_parquet(folder / "scores.parquet")
    test = scores[scores.split == "test"]
    assert (test.groupby("episode").fold.nunique() == 1).all()  # every recording is tested in one fold only
    assert set(test.episode) == set(manifest.episode)
    pooled = pd.read_csv(folder / "pooled.csv").set_index("model")
    assert set(pooled.index) == set(p["models"])
    anomalous = int((manifest.anomaly_type != "").sum())
    assert (pooled.anomalous_videos == anomalous).all()
    assert pooled.loc["clip_time", "auroc_index"] == 0.5 and (pooled.auroc_index_clip_time == 0.5).all()
    assert pooled.loc["clip_time", "auroc_paper_clip_time"] > 0.8  # the paper's protocol rewards time
    assert (pooled.auroc_index_lo <= pooled.auroc_index + 1e-9).all() and (pooled.auroc_index <= pooled.auroc_index_hi + 1e-9).all()
    assert pooled.loc["vision", "runs"] == 4 and pooled.loc["pixel_baseline", "runs"] == 1 and pooled.loc["torque_rule", "runs"] == 1
    assert pooled.loc["vision", "auroc_index_seed_sd"] >= 0 and pooled.loc["vision", "auroc_index_backbone_sd"] >= 0
    m = pd.read_csv(folder / "metrics.csv", keep_default_na=False)
    runs = m[(m.kind == "all") & (m.eval_set == "full")].groupby("model").size()
    assert runs["vision"] == 4 * 2 and runs["clip_time"] == 3  # (3 folds + 1 backbone seed) x 2 seeds; rules: once a fold
    kinds = pd.read_csv(folder / "by_kind.csv")
    assert set(kinds.kind) == set(manifest.anomaly_type) - {""}
    curve = pd.read_csv(folder / "curve.csv")
    assert curve.groupby("model")["quantile"].nunique().eq(26).all()


def test_fold_0_takes_the_single_split_runs_detectors_only_where_they_are_the_same_run(run):
    """Fold 0, backbone seed 0, detector seed 0 is the smoke sweep's run: its detectors are copied, not
    refitted; a model the sweep did not run, another detector seed, or one changed parameter is fitted."""
    _, _, p = run
    sweep_models = set(params.load("smoke.yaml")["models"])
    mine = study.run_name(p, 0, 0, p["seed"])
    for m in p["models"]:
        own = paths.scores_file(mine, m).read_bytes()
        if m in sweep_models:
            assert own == paths.scores_file("smoke", m).read_bytes(), m
        else:
            assert not paths.scores_file("smoke", m).exists() and own, m
    other_seed = paths.scores_file(study.run_name(p, 0, 0, p["seed"] + 1), "vision")
    assert other_seed.read_bytes() != paths.scores_file("smoke", "vision").read_bytes()
    q = study.fold_params(p, study.plan(p)[0], p["seed"])
    r = {**q, "seed": p["seed"], "name": "share_probe"}
    assert study.share_detector(p, q, r, "vision")
    assert not study.share_detector(p, q, {**r, "ae_epochs": r["ae_epochs"] + 1}, "vision")
    assert not study.share_detector(p, q, {**r, "seed": p["seed"] + 1}, "vision")
    assert not study.share_detector({**p, "study_share": ""}, q, r, "vision")


def test_the_claims_pair_models_on_the_same_clips_and_give_a_verdict(run):
    _, _, p = run
    c = study.read_claims(paths.run_dir(NAME) / "claims.csv")
    overall = c[c.kind == "all"].set_index("claim")
    assert {"vision > pixel_baseline", "vision+sensor > vision", "all > vision+sensor"} <= set(overall.index)
    rule_claims = overall[overall.b.isin(modalities.RULES)]
    assert len(rule_claims.b.unique()) == 1  # the best reference scorer, chosen on validation participants
    assert set(rule_claims.a) == {m for m in p["models"] if m in modalities.LEARNED}
    assert set(c.verdict) <= {"holds", "not shown", "reversed"}
    assert (overall["diff"] - (overall.auroc_a - overall.auroc_b)).abs().max() < 1e-9
    assert (overall.lo <= overall["diff"] + 1e-9).all() and (overall["diff"] <= overall.hi + 1e-9).all()
    assert overall.loc["vision > pixel_baseline", "paper"] == "+0.06"
    assert set(c.kind) - {"all"}  # per kind too


def test_mlflow_holds_the_study_parent_and_a_child_per_fold_and_stage(run):
    client = MlflowClient(tracking.tracking_uri())
    exp = client.get_experiment_by_name(tracking.EXPERIMENT)
    parents = client.search_runs([exp.experiment_id], f"attributes.run_name = 'study {NAME}'", order_by=["attributes.start_time ASC"])
    parent = parents[0]
    kids = {k.data.tags["model"]: k for k in
            client.search_runs([exp.experiment_id], f"tags.mlflow.parentRunId = '{parent.info.run_id}'")}
    stages = {f"fold{f}_bb{b}/{s}" for f, b in ((0, 0), (0, 1), (1, 0), (2, 0)) for s in ("finetune", "extract", "detect")}
    assert set(kids) == stages | {"pooled"} and all(k.info.status == "FINISHED" for k in kids.values())
    assert parent.info.status == "FINISHED" and parent.data.params["study_folds"] == "3"
    assert "fold1/bb0/seed1/vision/auroc_matched" in kids["fold1_bb0/detect"].data.metrics
    assert "pooled/vision/auroc_index" in kids["pooled"].data.metrics
    assert "val_macro_f1" in kids["fold2_bb0/finetune"].data.metrics
    # a local store keeps artifacts under results/, wherever the process ran
    assert client.get_run(kids["pooled"].info.run_id).info.artifact_uri.startswith(paths.mlflow_artifacts().as_uri())


def test_the_command_resumes_reproduces_and_executes_the_report(run, smoke):
    folder = paths.run_dir(NAME)
    claims = (folder / "claims.csv").read_bytes()
    score = paths.scores_file(study.run_name(run[2], 1, 0, 1), "vision")
    before = score.stat().st_mtime_ns
    r = subprocess.run([sys.executable, "-m", "madri_core", "study", "--params", "smoke_study.yaml", "--data", str(smoke),
                        "--quiet"], capture_output=True, text=True)
    assert r.returncode == 0, r.stdout[-2000:] + r.stderr[-2000:]
    assert r.stdout.count("fine-tuning reused") == 4 and "0 failed" in r.stdout
    assert score.stat().st_mtime_ns == before  # a finished detector is not refitted
    assert (folder / "claims.csv").read_bytes() == claims  # same seed, same machine: the same bytes
    assert "vision > pixel_baseline" in r.stdout  # the claims table is printed
    for fig in ("kinds.png", "matched_roc.png", "events.png"):
        assert (folder / fig).stat().st_size > 10_000, fig
    rec = recorded(paths.recorded(NAME, "06_study.ipynb"))
    assert set(rec["learned"]) <= set(rec["models"]) and rec["matched_auroc"]["clip_time"] == 0.5


# ------------------------------------------------------------------------------ the study on Dask executors
def _elsewhere(name: str, tmp_path):
    """The smoke study under another name (a params file extending smoke_study.yaml), its fine-tunings copied from
    the serial run's, so the executor's run fits every detector again (and reuses the features)."""
    import shutil
    pfile = tmp_path / f"{name}.yaml"
    pfile.write_text("extends: smoke_study.yaml\n")
    assert params.load(str(pfile))["name"] == name
    for src in paths.run_dir(NAME).glob("fold*_bb*/finetune"):
        shutil.copytree(src, paths.run_dir(name) / src.relative_to(paths.run_dir(NAME)))
    return pfile


def _study_cmd(pfile, smoke, *executor):
    return [sys.executable, "-m", "madri_core", "study", "--params", str(pfile), "--data", str(smoke), "--quiet",
            "--threads", "1", *executor]


def _same_outputs(name: str):
    for f in ("claims.csv", "pooled.csv", "by_kind.csv"):
        assert (paths.run_dir(name) / f).read_bytes() == (paths.run_dir(NAME) / f).read_bytes(), f


def test_a_local_dask_cluster_gives_the_serial_studys_outputs_byte_for_byte(run, smoke, tmp_path):
    """`--executor local:2 --threads 1`: two single-threaded worker processes fit the detectors side by side;
    claims, pooled and per-kind tables are the serial run's bytes; MLflow's stages, and under each detect stage
    every detector fit, say where they ran."""
    assert run[0] == 0
    pfile = _elsewhere("smoke_study_local", tmp_path)
    r = subprocess.run(_study_cmd(pfile, smoke, "--executor", "local:2"), capture_output=True, text=True, cwd=paths.ROOT)
    assert r.returncode == 0, r.stdout[-3000:] + r.stderr[-3000:]
    assert "executor local" in r.stdout and "0 failed" in r.stdout
    _same_outputs("smoke_study_local")
    timings = pd.read_csv(paths.run_dir("smoke_study_local") / "timings.csv")
    tasks = timings[timings.stage != "pooled"]  # (the analysis runs in the command's own process)
    assert set(timings.status) == {"FINISHED"} and tasks.host.notna().all() and set(tasks.device) == {"cpu"}
    client = MlflowClient(tracking.tracking_uri())
    exp = client.get_experiment_by_name(tracking.EXPERIMENT)
    parent = client.search_runs([exp.experiment_id], "attributes.run_name = 'study smoke_study_local'")[0]
    kids = client.search_runs([exp.experiment_id], f"tags.mlflow.parentRunId = '{parent.info.run_id}'")
    assert parent.data.tags["madri.executor"] == "local"
    assert all(k.info.status == "FINISHED" and k.data.tags.get("madri.host") for k in kids
               if k.data.tags["model"] != "pooled")
    detect = next(k for k in kids if k.data.tags["model"] == "fold1_bb0/detect")
    fits = client.search_runs([exp.experiment_id], f"tags.mlflow.parentRunId = '{detect.info.run_id}'")
    p = params.with_overrides(params.load(str(tmp_path / "smoke_study_local.yaml")), {"data_dir": str(smoke)})
    assert len(fits) == len(study.tasks_of(p).query("fold == 1 and kind not in ['finetune', 'extract']"))
    assert all(f.data.tags["madri.host"] and f.info.status == "FINISHED" for f in fits)
    vision = [f for f in fits if f.data.tags["madri.model"] == "vision"]
    assert len(vision) == 2 and all("auroc_matched" in f.data.metrics for f in vision)


def test_a_worker_killed_mid_study_loses_nothing_on_a_running_scheduler(run, smoke, tmp_path):
    """`--executor tcp://127.0.0.1:PORT` against a scheduler and two workers this test starts; one worker process
    is SIGKILLed while detector tasks run: its task runs again elsewhere and the outputs are the serial run's."""
    import os
    import signal
    import time

    import psutil

    from .conftest import free_port
    assert run[0] == 0
    name = "smoke_study_tcp"
    pfile = _elsewhere(name, tmp_path)
    port = free_port()
    sched = subprocess.Popen([sys.executable, "-m", "distributed.cli.dask_scheduler", "--host", "127.0.0.1", "--port",
                              str(port), "--no-dashboard"], stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL,
                             start_new_session=True)
    workers = subprocess.Popen([sys.executable, "-m", "distributed.cli.dask_worker", f"tcp://127.0.0.1:{port}",
                                "--nworkers", "2", "--nthreads", "1", "--no-dashboard"], cwd=paths.ROOT,
                               stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL, start_new_session=True)
    try:
        proc = subprocess.Popen(_study_cmd(pfile, smoke, "--executor", f"tcp://127.0.0.1:{port}"), cwd=paths.ROOT,
                                stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True)
        fitted = lambda: [m for m in paths.run_dir(name).glob("fold*_bb*/seed*/models/*/metrics.csv")  # noqa: E731
                          if not m.is_relative_to(paths.run_dir(name) / "fold0_bb0" / "seed0")]
        deadline = time.time() + 600
        while len(fitted()) < 2 and proc.poll() is None and time.time() < deadline:
            time.sleep(0.2)
        busy = [p for p in psutil.Process(workers.pid).children(recursive=True)
                if "spawn_main" in " ".join(p.cmdline())]
        assert proc.poll() is None and len(busy) == 2, "the study ended before a worker could be killed"
        victim = max(busy, key=lambda p: p.cpu_percent(interval=0.3))
        os.kill(victim.pid, signal.SIGKILL)
        out, _ = proc.communicate(timeout=900)
        assert proc.returncode == 0, out[-3000:]
        assert "executor tcp" in out and "0 failed" in out
        _same_outputs(name)
    finally:
        for p in (workers, sched):
            os.killpg(p.pid, signal.SIGKILL)
            p.wait(timeout=30)


def test_an_executor_that_cannot_run_the_study_is_refused_with_the_reason(smoke, tmp_path):
    from madri_core import executor as X
    with pytest.raises(X.ExecutorError, match="local:N needs"):
        X.parse("local:0")
    with pytest.raises(X.ExecutorError, match="expected serial, local:N"):
        X.parse("mpi")
    r = subprocess.run([sys.executable, "-m", "madri_core", "study", "--params", "smoke_study.yaml", "--data", str(smoke),
                        "--executor", "tcp://127.0.0.1:9"], capture_output=True, text=True, timeout=120)
    assert r.returncode == 2 and "no Dask scheduler answers there" in r.stderr
    ex = X.Serial()
    assert X.check(ex, str(smoke), str(paths.results_dir()), "sqlite:///x.db")


def test_the_slurm_executor_sizes_its_jobs_from_the_params():
    """Without a Slurm cluster at hand: the job script dask-jobqueue would submit carries the params' cores,
    memory, walltime and partition, one single-threaded worker a job."""
    from madri_core import executor as X
    p = params.with_overrides(params.load("smoke_study.yaml"), {"cluster_cores": 8, "cluster_memory": "32GB",
                                                                "cluster_walltime": "02:30:00", "cluster_queue": "gpu"})
    cluster = X.slurm_cluster(p)
    try:
        script = cluster.job_script()
    finally:
        cluster.close()
    assert "#SBATCH --cpus-per-task=8" in script and "#SBATCH -t 02:30:00" in script and "#SBATCH -p gpu" in script
    assert "--nthreads 1" in script and "--nthreads 8" not in script and "--memory-limit 29.80GiB" in script
    with pytest.raises(params.ParamsError, match="cluster_walltime"):
        params.with_overrides(p, {"cluster_walltime": "2h"})


def test_the_plan_counts_the_tasks_the_study_ran_and_runs_nothing(run, smoke):
    """`study --plan`: one fine-tuning and one extraction a fold and backbone seed, one detector task a model
    and seed — exactly the detector runs the serial study left — with --costs-from, each kind's measured seconds."""
    _, _, p = run
    tasks = study.tasks_of(p)
    fits = tasks[~tasks.kind.isin(["finetune", "extract"])]
    left = list(paths.run_dir(NAME).glob("fold*_bb*/seed*/models/*/metrics.csv"))
    assert len(fits) == len(left) and (tasks.kind == "finetune").sum() == 4
    before = sorted(paths.run_dir(NAME).rglob("*"))
    r = subprocess.run([sys.executable, "-m", "madri_core", "study", "--params", "smoke_study.yaml", "--data", str(smoke),
                        "--plan", "--costs-from", "smoke"], capture_output=True, text=True)
    assert r.returncode == 0, r.stderr[-2000:]
    assert f"{len(tasks)} tasks; serial on this machine" in r.stdout and "pixel_baseline" in r.stdout
    assert sorted(paths.run_dir(NAME).rglob("*")) == before
