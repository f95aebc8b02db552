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

    with pytest.MonkeyPatch.context() as mp:
        mp.setattr(ft_stage, "run", run_stage)
        mp.setattr(ft, "clip_tensors", clip_tensors)
        mp.setattr(grammar, "sequences", grammar_sequences)
        rc = study.run("smoke_study.yaml", str(smoke), progress=False)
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
