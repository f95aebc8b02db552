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
