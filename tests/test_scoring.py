"""The paper's threshold sweep, AUROC, deployable thresholds, delays and false alarms on hand-computed cases."""
import numpy as np
import pandas as pd
import pytest

from madri_core import scoring


def bootstrap_auroc_loop(scores, labels, videos, n: int = 1000, seed: int = 0) -> tuple[float, float]:
    """The interval by its definition, one resample at a time."""
    scores, labels, videos = np.asarray(scores, float), np.asarray(labels, bool), np.asarray(videos)
    groups = [np.flatnonzero(videos == v) for v in pd.unique(videos)]
    rng = np.random.default_rng(seed)
    draws = rng.integers(0, len(groups), (n, len(groups)))
    vals = []
    for d in draws:
        idx = np.concatenate([groups[i] for i in d])
        a = scoring.auroc(labels[idx], scores[idx])
        if np.isfinite(a):
            vals.append(a)
    if len(vals) < max(10, n // 10):
        return np.nan, np.nan
    return float(np.percentile(vals, 2.5)), float(np.percentile(vals, 97.5))


def test_minmax_is_per_video():
    s = np.array([1.0, 3.0, 5.0, 10.0, 20.0, 7.0, 7.0])
    v = np.array(["a", "a", "a", "b", "b", "c", "c"])
    np.testing.assert_allclose(scoring.minmax_per_video(s, v), [0, 0.5, 1, 0, 1, 0, 0])


def test_paper_sweep_on_a_hand_computed_case():
    # video a: errors 1, 2, 3, 4 (last two anomalous) -> 0, 1/3, 2/3, 1
    # video b: errors 10, 30, 20 (middle anomalous)   -> 0, 1, 0.5
    s = np.array([1, 2, 3, 4, 10, 30, 20.0])
    y = np.array([0, 0, 1, 1, 0, 1, 0], bool)
    v = np.array(list("aaaabbb"))
    r = scoring.paper_protocol(s, y, v, n_thresholds=101)
    # threshold in (0.5, 2/3]: alarms on 2/3, 1, 1 -> all 3 anomalies, no false alarm: F1 = 1
    assert r["f1"] == pytest.approx(1.0)
    assert 0.5 < r["threshold"] <= 2 / 3 + 1e-9
    # on raw scores no single threshold is perfect (video b's normal 20 > video a's anomalous 3, 4)
    assert scoring.auroc(y, s) == pytest.approx(8 / 12)  # pairs (anomalous > normal): 3:2, 4:2, 30:4 of 3 x 4


def test_auroc_and_aupr_by_hand():
    y = np.array([0, 0, 1, 1])
    s = np.array([0.1, 0.4, 0.35, 0.8])
    m = scoring.evaluate(s, pd.DataFrame({"anomaly": y.astype(bool), "episode": list("aabb"), "end_s": [1, 2, 1, 2],
                                          "start_s": [0, 1, 0, 1], "onset_s": [np.nan, np.nan, 0.0, 0.0]}),
                         threshold=0.5, n_boot=20)
    assert m["auroc"] == pytest.approx(0.75)
    assert m["aupr"] == pytest.approx((1 + 2 / 3) / 2)  # precisions at the two positives' ranks
    assert m["precision_deploy"] == 1.0 and m["recall_deploy"] == 0.5


def test_deployable_thresholds_never_use_the_minimum():
    normal = np.arange(1, 101, dtype=float)
    assert scoring.fit_threshold(normal, "percentile", 95) == pytest.approx(95.05)
    assert scoring.fit_threshold(normal, "mean_std", k=3) == pytest.approx(normal.mean() + 3 * normal.std())
    assert scoring.fit_threshold(normal, "percentile", 95) > normal.min()
    for bad in ({"percentile": 0.0}, {"percentile": 10.0}, {"percentile": 100.0}):
        with pytest.raises(ValueError, match="percentile"):
            scoring.fit_threshold(normal, "percentile", **bad)
    with pytest.raises(ValueError, match="at least 2"):
        scoring.fit_threshold([1.0], "percentile")


def test_false_alarms_per_min_counts_alarmed_clips_of_normal_videos():
    df = pd.DataFrame({"a": [1, 0, 1, 0, 0, 1, 0, 0], "y": [0, 1, 1, 1, 0, 0, 0, 0], "v": list("aaaabbbb")})
    assert scoring.false_alarms_per_min(df.a, df.y, df.v, np.full(8, 2.0)) == pytest.approx(1 / (8 / 60))


def test_bootstrap_resamples_videos_and_brackets_the_estimate():
    rng = np.random.default_rng(0)
    v = np.repeat(np.arange(20), 10)
    y = rng.random(200) < 0.3
    s = y * 1.0 + rng.normal(0, 0.8, 200)
    lo, hi = scoring.bootstrap_auroc(s, y, v, n=300, seed=1)
    a = scoring.auroc(y, s)
    assert lo < a < hi and hi - lo < 0.3
    assert scoring.bootstrap_auroc(s, y, v, n=300, seed=1) == (lo, hi)  # same seed, same interval
    # the all-resamples-at-once computation equals resampling one at a time, ties and uneven videos included
    v2 = np.repeat(np.arange(12), rng.integers(3, 15, 12))
    y2 = rng.random(len(v2)) < 0.3
    s2 = np.round(y2 + rng.normal(0, 0.8, len(v2)), 1)
    assert scoring.bootstrap_auroc(s2, y2, v2[::-1], n=200, seed=3) == \
        pytest.approx(bootstrap_auroc_loop(s2, y2, v2[::-1], n=200, seed=3), abs=1e-12)


def test_the_threshold_sweep_equals_sklearns_f1_at_every_threshold():
    from sklearn.metrics import f1_score
    rng = np.random.default_rng(4)
    v = np.repeat(np.arange(6), 15)
    y = rng.random(len(v)) < 0.4
    s = np.round(y + rng.normal(0, 1.0, len(v)), 1)
    got = scoring.paper_protocol(s, y, v, 50)
    f1 = [f1_score(y, got["normalised"] >= t, zero_division=0.0) for t in np.linspace(0, 1, 50)]
    best = max(i for i, f in enumerate(f1) if f == max(f1))  # ties: the higher threshold
    assert got["f1"] == pytest.approx(max(f1)) and got["threshold"] == pytest.approx(np.linspace(0, 1, 50)[best])


def _episodes(n_anom=4, n_norm=4, clips=10, onset=5):
    """Recordings of `clips` clips; anomalous ones labelled from clip `onset` to the end (as the paper)."""
    rows = []
    for v in range(n_anom + n_norm):
        for k in range(clips):
            rows.append({"episode": f"e{v}", "clip": k, "start_s": 2.0 * k, "end_s": 2.0 * k + 2, "anomaly": v < n_anom and k >= onset,
                         "onset_s": 2.0 * onset if v < n_anom else np.nan})
    return pd.DataFrame(rows)


def test_a_scorer_that_knows_only_time_gets_half_when_time_matched():
    df = _episodes(n_anom=20, n_norm=20)
    rng = np.random.default_rng(0)
    time_only = df.start_s.to_numpy() + rng.normal(0, 0.3, len(df))  # noisy time, nothing else
    paper = df[df.episode.isin([f"e{i}" for i in range(20)])]
    m_paper = scoring.evaluate(time_only[paper.index], paper, threshold=1.0, n_boot=20)
    assert m_paper["auroc"] > 0.9 and m_paper["auroc_clip_time"] == 1.0  # the paper's set: time alone wins
    m = scoring.evaluate(time_only, df, threshold=1.0, n_boot=20)
    assert abs(m["auroc_matched"] - 0.5) < 0.05 and m["auroc_matched_clip_time"] == 0.5
    assert m["n_matched_anomalous"] == 100
    # a scorer that sees the failure (+1 on anomalous clips) is still found when time-matched
    seen = time_only + df.anomaly.to_numpy() * 3.0
    assert scoring.evaluate(seen, df, threshold=1.0, n_boot=20)["auroc_matched"] > 0.95


def test_time_matched_auroc_by_hand_and_the_chance_references():
    # video a: anomalous from clip 1; video b normal. Pairs at the same index: clip 1 (0.9 vs 0.2), clip 2 (0.3 vs 0.3)
    s = [0.1, 0.9, 0.3, 0.5, 0.2, 0.3]
    y = [0, 1, 1, 0, 0, 0]
    auc, n = scoring.matched_auroc(s, y, list("aaabbb"), [0, 1, 2, 0, 1, 2])
    assert auc == pytest.approx((1 + 0.5) / 2) and n == 2
    df = pd.DataFrame({"episode": list("aaabbb"), "clip": [0, 1, 2, 0, 1, 2], "anomaly": np.array(y, bool),
                       "start_s": [0, 2, 4, 0, 2, 4.0], "end_s": [2, 4, 6, 2, 4, 6.0], "onset_s": [2.0] * 3 + [np.nan] * 3})
    m = scoring.evaluate(np.array(s), df, threshold=0.4, n_boot=20)
    assert m["prevalence"] == pytest.approx(2 / 6) and m["f1_flag_all"] == pytest.approx(2 * (1 / 3) / (1 + 1 / 3))
    assert m["auroc_matched"] == pytest.approx(0.75) and m["auroc_matched_clip_time"] == 0.5
    assert np.isnan(scoring.matched_auroc(s[:3], y[:3], list("aaa"), [0, 1, 2])[0])  # no normal video: undefined


def test_matched_aupr_is_half_for_time_and_chance_and_high_for_a_scorer_that_sees_the_failure():
    df = _episodes(n_anom=20, n_norm=20)
    y, v, k = df.anomaly.to_numpy(), df.episode.to_numpy(), df["clip"].to_numpy()
    assert scoring.matched_aupr(df.start_s, y, v, k) == pytest.approx(0.5)  # constant within an index: a tie
    rng = np.random.default_rng(1)
    noise = rng.normal(0, 1, len(df))
    assert abs(scoring.matched_aupr(noise, y, v, k) - 0.5) < 0.08
    assert scoring.matched_aupr(noise + 4 * y, y, v, k) > 0.95


def paired_bootstrap_loop(a, b, labels, videos, key, fold, n, seed):
    """The paired interval by its definition: each resample builds the resampled clip set (a video drawn twice
    counts twice) and takes both models' matched AUROC on it; pairs within a key and fold."""
    a, b, labels, videos = np.asarray(a, float), np.asarray(b, float), np.asarray(labels, bool), np.asarray(videos)
    order = pd.unique(videos)
    groups = [np.flatnonzero(videos == v) for v in order]
    w = scoring.resample_weights(len(order), n, seed)  # the same draws, as counts per video
    k = np.array([f"{f}/{x}" for f, x in zip(fold, key)])
    vals = []
    for r in range(n):
        idx, vid = [], []
        for g, c in enumerate(w[r].astype(int)):
            for copy in range(c):
                idx.append(groups[g])
                vid += [f"{order[g]}#{copy}"] * len(groups[g])
        if not idx:
            continue
        idx = np.concatenate(idx)
        ra, na = scoring.matched_auroc(a[idx], labels[idx], np.array(vid), k[idx])
        rb, _ = scoring.matched_auroc(b[idx], labels[idx], np.array(vid), k[idx])
        if na and np.isfinite(ra):
            vals.append(ra - rb)
    return np.percentile(vals, [2.5, 97.5])


def test_the_paired_bootstrap_matches_brute_force_resampling():
    df = _episodes(n_anom=3, n_norm=3, clips=4, onset=2)
    rng = np.random.default_rng(3)
    y = df.anomaly.to_numpy()
    a = rng.normal(0, 1, len(df)) + 1.0 * y
    b = rng.normal(0, 1, len(df)) + 0.3 * y
    fold = np.where(df.episode.isin(["e0", "e3", "e4"]), 0, 1)
    r = scoring.paired_bootstrap(a, b, y, df.episode.to_numpy(), df["clip"].to_numpy(), fold, n=300, seed=5)
    lo, hi = paired_bootstrap_loop(a, b, y, df.episode.to_numpy(), df["clip"].to_numpy(), fold, 300, 5)
    assert r["lo"] == pytest.approx(lo) and r["hi"] == pytest.approx(hi)
    k = np.array([f"{f}/{x}" for f, x in zip(fold, df["clip"])])
    assert r["auroc_a"] == pytest.approx(scoring.matched_auroc(a, y, df.episode, k)[0])
    assert r["diff"] == pytest.approx(r["auroc_a"] - r["auroc_b"]) and r["lo"] <= r["diff"] <= r["hi"]


def test_paired_runs_average_like_their_aurocs_and_nan_runs_skip_other_folds():
    df = _episodes(n_anom=4, n_norm=4, clips=4, onset=2)
    rng = np.random.default_rng(4)
    y, v, k = df.anomaly.to_numpy(), df.episode.to_numpy(), df["clip"].to_numpy()
    S = rng.normal(0, 1, (3, len(df))) + y
    r = scoring.paired_bootstrap(S, np.zeros(len(df)), y, v, k, n=50)
    assert r["auroc_a"] == pytest.approx(np.mean([scoring.matched_auroc(s, y, v, k)[0] for s in S]))
    fold = np.where(df.episode.isin(["e0", "e1", "e4", "e5"]), 0, 1)
    S2 = S.copy()
    S2[2, fold == 1] = np.nan  # run 2 belongs to fold 0 only
    r2 = scoring.paired_bootstrap(S2, np.zeros(len(df)), y, v, k, fold, n=50)
    kk = np.array([f"{f}/{x}" for f, x in zip(fold, k)])
    f0, f1 = fold == 0, fold == 1
    C0 = np.mean([scoring.matched_auroc(s[f0], y[f0], v[f0], kk[f0])[0] for s in S2])
    C1 = np.mean([scoring.matched_auroc(s[f1], y[f1], v[f1], kk[f1])[0] for s in S2[:2]])
    pairs0, pairs1 = 2 * 2 * 2, 2 * 2 * 2  # clip indices 2 and 3: 2 anomalous x 2 normal clips each, per fold
    assert r2["auroc_a"] == pytest.approx((C0 * pairs0 + C1 * pairs1) / (pairs0 + pairs1))


def test_one_models_matched_auroc_over_runs_is_the_mean_of_its_runs_with_a_video_resampled_interval():
    """`matched_auroc_over_runs`: the pooled matched AUROC of one model's runs (what the study reports per model),
    the mean of the runs' matched AUROCs where every run scored every clip, the paired comparison's AUROC of a,
    and an interval that holds it; the same seed gives the same interval."""
    df = _episodes(n_anom=6, n_norm=6, clips=4, onset=2)
    rng = np.random.default_rng(8)
    y, v, k = df.anomaly.to_numpy(), df.episode.to_numpy(), df["clip"].to_numpy()
    S = rng.normal(0, 1, (3, len(df))) + 0.8 * y
    r = scoring.matched_auroc_over_runs(S, y, v, k, n=200, seed=2)
    assert r["auroc"] == pytest.approx(np.mean([scoring.matched_auroc(s, y, v, k)[0] for s in S]))
    assert r["auroc"] == pytest.approx(scoring.paired_bootstrap(S, np.zeros(len(df)), y, v, k, n=200, seed=2)["auroc_a"])
    assert r["lo"] < r["auroc"] < r["hi"] and r == scoring.matched_auroc_over_runs(S, y, v, k, n=200, seed=2)
    flat = scoring.matched_auroc_over_runs(np.zeros((2, len(df))), y, v, k, n=200)
    assert flat["auroc"] == 0.5 and flat["lo"] == flat["hi"] == 0.5  # every pair a tie


@pytest.mark.parametrize("lo,hi,expected,v", [(0.01, 0.2, 0.06, "holds"), (-0.2, -0.01, 0.06, "reversed"),
                                              (-0.1, 0.1, 0.06, "not shown"), (-0.3, -0.1, -0.10, "holds"),
                                              (np.nan, np.nan, 0.1, "not shown")])
def test_verdicts(lo, hi, expected, v):
    assert scoring.verdict(lo, hi, expected) == v
