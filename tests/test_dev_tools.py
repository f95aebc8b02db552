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
