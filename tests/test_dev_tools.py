"""The development tools' own computations (tools/), on tables made here."""
import sys
from pathlib import Path

import numpy as np
import pandas as pd

sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "tools"))
import dev_validation as D  # noqa: E402


def _clips(per_episode: int = 200) -> pd.DataFrame:
    eps = [f"e{i}" for i in range(6)]
    return pd.DataFrame({"episode": np.repeat(eps, per_episode), "anomaly_type": np.repeat(["", "", "", "", "", "drop_cup"],
                                                                                        per_episode)})


def test_last_clip_tails_puts_each_normal_recordings_last_clip_against_the_others():
    df = _clips()
    rng = np.random.default_rng(0)
    a, b = rng.random(len(df)), rng.random(len(df))
    last = (df.groupby("episode").cumcount(ascending=False) == 0).to_numpy()
    a[last] += 10  # block a is high on every last clip, b is not
    a[(df.anomaly_type != "").to_numpy()] += 100  # and on every clip of the failure's recording
    df["score"] = b
    out = D.last_clip_tails(df, {"a": a, "b": b})
    hi, lo = "last clip above (5)", "others above (995)"  # the failure's recording is not counted
    assert out.loc["a", hi] == 1.0 and out.loc["a", lo] <= 0.01  # the rest of the top 1 %
    assert out.loc["b", hi] <= 0.2 and out.loc["a", "last median"] > out.loc["a", "others median"]
    assert 0.9 < out.loc["a", "normal q99"] < 1.0  # the 99th percentile of the normal recordings' clips alone


def test_normal_tail_names_the_block_that_leads_the_normal_clips_highest_scores_and_each_persons_tail():
    df = _clips().assign(participant=lambda d: np.where(d.episode.isin(["e0", "e1", "e2"]), "P7", "P8"))
    rng = np.random.default_rng(0)
    a, b = rng.random(len(df)), rng.random(len(df))
    spikes = rng.choice(np.flatnonzero((df.anomaly_type == "").to_numpy()), 20, replace=False)
    a[spikes] += 5  # block a makes the normal clips' highest scores
    a[(df.anomaly_type != "").to_numpy()] += 100  # the failure's clips: higher still, but not counted
    b[(df.participant == "P8").to_numpy()] += 2  # block b runs high for one person
    df["score"] = a + 0.1 * b
    out = D.normal_tail(df, {"a": a, "b": b})
    lead = "leads top 0.01 (10)"  # 1 % of the 1,000 normal clips
    assert out.loc["a", lead] == 10 and out.loc["b", lead] == 0
    assert out.loc["b", "P8 q99"] > out.loc["b", "P7 q99"] + 1.5 and out.loc["a", "median there"] > 5
    # with the decoded actions: a's spikes are where the decoder disagrees with the label, b's are not
    df["action_idx"] = 0
    decoded = np.zeros(len(df), int)
    decoded[spikes] = 3
    out = D.normal_tail(df, {"a": a, "b": b}, decoded=decoded)
    assert out.loc["a", "decoded != label"] == 1.0 and out.loc["b", "decoded != label"] <= 0.1
    assert out.loc["all clips", "decoded != label"] == 0.02  # 20 of the 1,000 normal clips


class _Scores:
    """A detector whose stream score is the clip's first column (what `people_folds` asks of a detector)."""

    def stream_scores(self, X, episodes, end_s):
        return np.asarray(X[:, 0], float)


def _people(seed: int, lift: float):
    """Four people, 5 normal recordings and 2 failures each (30 clips, 1 s apart; onset at 15 s); the failures'
    clips past the onset score `lift` higher."""
    rng = np.random.default_rng(seed)
    rows = []
    for who in ("P1", "P2", "P3", "P4"):
        for r in range(7):
            kind = "" if r < 5 else "collision"
            for c in range(30):
                rows.append({"episode": f"{who}_{r}", "participant": who, "anomaly_type": kind, "clip": c,
                             "end_s": float(c + 1), "onset_s": 15.0 if kind else np.nan})
    df = pd.DataFrame(rows)
    score = rng.normal(size=len(df)) + lift * ((df.anomaly_type != "") & (df.end_s > 15.0)).to_numpy()
    return df, score[:, None]


def test_people_folds_outcomes_are_each_recordings_and_compare_pairwise_with_monitor_compare(tmp_path):
    """--outcomes: each monitored recording once, the summary's counts recomputable from the file, and two arms on
    the same recordings go through `monitor-compare`'s paired tests (the arm whose failures stand out detects them)."""
    from madri_core.live.compare import compare
    groups = [["P1", "P2"], ["P3", "P4"]]
    df, X = _people(0, lift=8.0)
    strong = D.people_folds({}, df, _Scores(), X, groups, 1.0, outcomes=tmp_path / "strong")
    _, Xw = _people(0, lift=0.0)
    D.people_folds({}, df, _Scores(), Xw, groups, 1.0, outcomes=tmp_path / "weak")
    rec = pd.read_csv(tmp_path / "strong" / "recordings.csv")
    assert sorted(rec.episode) == sorted(df.episode.unique())  # every recording, once: each person in one fold
    failures = rec[rec.kind != "normal"]
    assert strong.set_index("kind").loc["all failures", "detail"].startswith(f"{int(failures.detected.sum())}/8")
    assert failures.detected.all() and failures.delay_s.between(0, 3).all()
    table, tests = compare({"weak": tmp_path / "weak", "strong": tmp_path / "strong"})
    t = tests.iloc[0]
    assert (t.arm, t.against, t.detected, t.failures) == ("strong", "weak", 8, 8)
    assert t.reference_detected < 8 and t.detection_p < 1.0


def test_outcomes_refuse_folds_that_share_a_person(tmp_path):
    import pytest
    df, X = _people(1, lift=8.0)
    with pytest.raises(ValueError, match="share a person"):
        D.people_folds({}, df, _Scores(), X, [["P1", "P2"], ["P2", "P3"]], 1.0, outcomes=tmp_path / "x")
    assert not (tmp_path / "x" / "recordings.csv").exists()
