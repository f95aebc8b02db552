"""From reconstruction errors to alarms and metrics.

- The paper's protocol (an offline oracle: it uses the labels and each whole video): per video,
  min-max normalise the errors to [0, 1]; sweep thresholds over [0, 1]; keep the one maximising F1
  against the clip labels (pooled over clips).
- Deployable thresholds use no anomaly labels: a high percentile, or mean + k std, of the errors on
  normal validation clips, applied clip by clip as clips complete. Never the minimum score.
"""
from __future__ import annotations

import numpy as np
import pandas as pd
from sklearn.metrics import average_precision_score, f1_score, precision_score, recall_score, roc_auc_score

from .events import detection_delays, event_metrics


def minmax_per_video(scores: np.ndarray, videos: np.ndarray) -> np.ndarray:
    """Scores scaled to [0, 1] within each video (a constant video maps to 0)."""
    scores = np.asarray(scores, float)
    out = np.zeros_like(scores)
    for v in pd.unique(videos):
        m = videos == v
        lo, hi = scores[m].min(), scores[m].max()
        out[m] = (scores[m] - lo) / (hi - lo) if hi > lo else 0.0
    return out


def paper_protocol(scores, labels, videos, n_thresholds: int = 100) -> dict:
    """Best F1 over `n_thresholds` thresholds in [0, 1] on per-video min-max scores (ties: the higher
    threshold). Returns f1, threshold, and the normalised scores."""
    labels = np.asarray(labels, bool)
    norm = minmax_per_video(scores, np.asarray(videos))
    thresholds = np.linspace(0.0, 1.0, n_thresholds)
    pred = norm[None, :] >= thresholds[:, None]  # thresholds x clips
    tp = (pred & labels).sum(1)
    denom = pred.sum(1) + labels.sum()  # F1 = 2 tp / (predicted + actual positives); 0 where both are 0
    f1 = np.where(denom > 0, 2 * tp / np.maximum(denom, 1), 0.0)
    best = len(f1) - 1 - int(np.argmax(f1[::-1]))  # ties: the higher threshold
    return {"f1": float(f1[best]), "threshold": float(thresholds[best]), "normalised": norm}


def fit_threshold(normal_val_scores, method: str = "percentile", percentile: float = 95.0, k: float = 3.0) -> float:
    """A threshold from normal validation errors only: their `percentile`, or mean + k std."""
    s = np.asarray(normal_val_scores, float)
    if s.size < 2:
        raise ValueError(f"a threshold needs at least 2 normal validation scores, got {s.size}")
    if method == "percentile":
        if not 50.0 <= percentile < 100.0:
            raise ValueError(f"percentile must lie in [50, 100), got {percentile}")
        return float(np.percentile(s, percentile))
    if method == "mean_std":
        if k <= 0:
            raise ValueError(f"k must be > 0, got {k}")
        return float(s.mean() + k * s.std())
    raise ValueError(f"unknown threshold method {method!r}; choose percentile or mean_std")


def false_alarms_per_min(alarms, labels, videos, durations_s) -> float:
    """Alarmed clips per minute of normal test video (videos without any anomalous clip)."""
    df = pd.DataFrame({"a": np.asarray(alarms, bool), "y": np.asarray(labels, bool), "v": videos,
                       "d": np.asarray(durations_s, float)})
    normal = df.groupby("v").filter(lambda g: not g.y.any())
    if normal.empty:
        return np.nan
    return float(normal.a.sum() / (normal.d.sum() / 60.0))


def normal_video(labels, videos) -> np.ndarray:
    """Per clip: does it belong to a video without any anomalous clip."""
    y = pd.Series(np.asarray(labels, bool))
    return ~y.groupby(np.asarray(videos)).transform("any").to_numpy()


def matched_auroc(scores, labels, videos, key) -> tuple[float, int]:
    """AUROC of the anomalous clips against clips of normal videos (videos without an anomalous clip) with
    the same `key` (the clip index, the task phase), ties counting 1/2: a score that knows only where in
    the recording or the task a clip sits gets 0.5. (Labels run from the onset to the end of a recording,
    so on the paper's set the clip's time alone ranks anomalies high.) Returns (AUROC, anomalous clips that
    had a normal clip with their key)."""
    df = pd.DataFrame({"s": np.asarray(scores, float), "y": np.asarray(labels, bool), "k": np.asarray(key)})
    neg = df[normal_video(labels, videos)]
    neg_by_key = {k: np.sort(g.s.to_numpy()) for k, g in neg.groupby("k")}
    num, pairs, matched = 0.0, 0, 0
    for k, g in df[df.y].groupby("k"):
        n = neg_by_key.get(k)
        if n is None:
            continue
        p = g.s.to_numpy()
        below, upto = np.searchsorted(n, p, "left"), np.searchsorted(n, p, "right")
        num += float(below.sum() + 0.5 * (upto - below).sum())
        pairs += len(p) * len(n)
        matched += len(p)
    return (num / pairs if pairs else np.nan), matched


def matched_aupr(scores, labels, videos, key) -> float:
    """Average precision on a balanced, matched set: anomalous clips against normal-video clips with their
    key, each key's normal clips weighted to count as many as its anomalous clips (keys without both are
    left out). Chance, and a score that knows only the key, get 0.5."""
    df = pd.DataFrame({"s": np.asarray(scores, float), "y": np.asarray(labels, bool), "k": np.asarray(key),
                       "n": normal_video(labels, videos)})
    df = df[df.y | df.n]
    pos, neg = df[df.y].groupby("k").size(), df[df.n & ~df.y].groupby("k").size()
    both = pos.index.intersection(neg.index)
    df = df[df.k.isin(both)]
    if not len(both):
        return np.nan
    w = np.where(df.y, 1.0, df.k.map(pos).to_numpy(float) / df.k.map(neg).to_numpy(float))
    return float(average_precision_score(df.y, df.s, sample_weight=w))


# ---------------------------------------------------------------- events at a deployable threshold
# ---------------------------------------------------------------- paired comparisons
def _pair_tables(scores, labels, videos, key, fold=None):
    """Per (anomalous video, normal video): summed pair wins (ties 1/2) and pair counts, over anomalous clips
    against normal-video clips with the same key (and fold). `scores`: clips, or runs x clips (the wins are
    averaged over the runs that scored both clips, NaN elsewhere: AUROC is linear in them, so this is the mean
    AUROC over runs)."""
    S = np.atleast_2d(np.asarray(scores, float))
    y = np.asarray(labels, bool)
    vid, order = pd.factorize(np.asarray(videos))
    g = len(order)
    k = pd.factorize(pd.Series(list(zip(np.asarray(key), np.zeros(len(y)) if fold is None else np.asarray(fold)))))[0]
    nv = normal_video(y, videos)
    C, M = np.zeros((g, g)), np.zeros((g, g))
    for kk in np.unique(k[y]):
        p = np.flatnonzero(y & (k == kk))
        q = np.flatnonzero(nv & (k == kk))
        if not len(q):
            continue
        sp, sq = S[:, p][:, :, None], S[:, q][:, None, :]
        valid = np.isfinite(sp) & np.isfinite(sq)  # a run scores only its own fold's clips
        runs = valid.sum(0)
        if not runs.any():
            continue
        win = np.where(valid, (sp > sq) + 0.5 * (sp == sq), 0.0).sum(0) / np.maximum(runs, 1)
        np.add.at(C, (vid[p][:, None], vid[q][None, :]), win)
        np.add.at(M, (vid[p][:, None], vid[q][None, :]), (runs > 0).astype(float))
    return C, M, g


def resample_weights(n_videos: int, n: int, seed: int) -> np.ndarray:
    """n x videos: how often each video is drawn in each of `n` resamples with replacement."""
    draws = np.random.default_rng(seed).integers(0, n_videos, (n, n_videos))
    w = np.zeros((n, n_videos))
    np.add.at(w, (np.arange(n)[:, None], draws), 1.0)
    return w


def paired_bootstrap(scores_a, scores_b, labels, videos, key, fold=None, n: int = 2000, seed: int = 0) -> dict:
    """Matched AUROC of model a minus model b on the same clips (both scored on every clip given), with a
    95 % interval from resampling whole videos (anomalous and normal alike) with replacement; pairs only
    within a key (clip index or phase) and fold, so scores of different folds' detectors are never ranked
    against each other. scores_*: clips, or runs (seeds) x clips. Returns auroc_a, auroc_b, diff, lo, hi."""
    Ca, M, g = _pair_tables(scores_a, labels, videos, key, fold)
    Cb, _, _ = _pair_tables(scores_b, labels, videos, key, fold)
    if M.sum() == 0:
        return {"auroc_a": np.nan, "auroc_b": np.nan, "diff": np.nan, "lo": np.nan, "hi": np.nan}
    a, b = Ca.sum() / M.sum(), Cb.sum() / M.sum()
    lo, hi = _video_interval(Ca - Cb, M, g, n, seed)
    return {"auroc_a": float(a), "auroc_b": float(b), "diff": float(a - b), "lo": float(lo), "hi": float(hi)}


def _video_interval(W, M, g: int, n: int, seed: int) -> tuple[float, float]:
    """95 % interval of sum(W) / sum(M) over `n` resamples of the `g` videos with replacement (W, M: video x video
    tables of `_pair_tables`); NaN with too few resamples that have pairs."""
    w = resample_weights(g, n, seed)
    den = np.einsum("ri,ij,rj->r", w, M, w)
    ok = den > 0
    d = np.einsum("ri,ij,rj->r", w, W, w)[ok] / den[ok]
    return tuple(np.percentile(d, [2.5, 97.5])) if len(d) >= max(10, n // 10) else (np.nan, np.nan)


def matched_auroc_over_runs(scores, labels, videos, key, fold=None, n: int = 2000, seed: int = 0) -> dict:
    """Matched AUROC of one model over its runs (runs x clips, NaN where a run did not score a clip: another
    fold's), pairs only within a key and fold, the mean over the runs that scored both clips of a pair, with a
    95 % interval from resampling whole videos with replacement (as `paired_bootstrap`). Returns auroc, lo, hi."""
    C, M, g = _pair_tables(scores, labels, videos, key, fold)
    if M.sum() == 0:
        return {"auroc": np.nan, "lo": np.nan, "hi": np.nan}
    lo, hi = _video_interval(C, M, g, n, seed)
    return {"auroc": float(C.sum() / M.sum()), "lo": float(lo), "hi": float(hi)}


def verdict(lo: float, hi: float, expected: float = 1.0) -> str:
    """A claim that a beats b (expected > 0; < 0: b beats a) against the interval of a - b."""
    if not (np.isfinite(lo) and np.isfinite(hi)):
        return "not shown"
    sign = 1.0 if expected >= 0 else -1.0
    if sign * lo > 0 and sign * hi > 0:
        return "holds"
    if sign * lo < 0 and sign * hi < 0:
        return "reversed"
    return "not shown"


def auroc(y, s) -> float:
    """The clip AUROC of scores `s` for labels `y`; NaN when `y` holds one class only."""
    return float(roc_auc_score(y, s)) if 0 < np.sum(y) < len(y) else np.nan


def bootstrap_auroc(scores, labels, videos, n: int = 1000, seed: int = 0) -> tuple[float, float]:
    """95 % interval of the clip AUROC, resampling whole videos with replacement (a video drawn twice
    counts twice). All resamples at once: a resample is a vector of per-video draw counts w, and its
    AUROC is sum_ij w[v(i)] w[v(j)] [s_i > s_j] / (P N) over anomalous i and normal j (ties count 1/2),
    so one (anomalous clips x videos) table of pair counts serves every resample."""
    scores, labels, videos = np.asarray(scores, float), np.asarray(labels, bool), np.asarray(videos)
    pos, neg = np.flatnonzero(labels), np.flatnonzero(~labels)
    if not len(pos) or not len(neg):
        return np.nan, np.nan
    vid, order = pd.factorize(videos)  # video index per clip, videos in order of appearance
    g = len(order)
    w = resample_weights(g, n, seed)  # per resample, how often each video was drawn
    sp, sn = scores[pos], scores[neg]
    pair = (sp[:, None] > sn[None, :]) + 0.5 * (sp[:, None] == sn[None, :])  # anomalous x normal clips
    by_video = np.zeros((len(pos), g))
    np.add.at(by_video.T, vid[neg], pair.T)  # anomalous clips x videos: pair counts against each video's normal clips
    num = (w[:, vid[pos]] * (w @ by_video.T)).sum(1)
    n_pos = w @ np.bincount(vid[pos], minlength=g)
    n_neg = w @ np.bincount(vid[neg], minlength=g)
    ok = (n_pos > 0) & (n_neg > 0)
    vals = num[ok] / (n_pos[ok] * n_neg[ok])
    if len(vals) < max(10, n // 10):
        return np.nan, np.nan
    return float(np.percentile(vals, 2.5)), float(np.percentile(vals, 97.5))


def evaluate(scores, clips: pd.DataFrame, threshold: float, threshold_k: float | None = None,
             n_thresholds: int = 100, n_boot: int = 1000, seed: int = 0) -> dict:
    """Every metric of one model on one evaluation set. `clips` has episode, anomaly, end_s, start_s,
    onset_s; `threshold` (and optionally `threshold_k`) were fitted on normal validation clips."""
    s = np.asarray(scores, float)
    y = clips.anomaly.to_numpy(bool)
    v = clips.episode.to_numpy()
    alarms = s > threshold
    paper = paper_protocol(s, y, v, n_thresholds)
    lo, hi = bootstrap_auroc(s, y, v, n_boot, seed)
    delays = detection_delays(alarms, y, v, clips.end_s, clips.onset_s)
    out = {"n_clips": len(s), "n_videos": len(pd.unique(v)), "n_anomalous_clips": int(y.sum()),
           "auroc": auroc(y, s), "auroc_lo": lo, "auroc_hi": hi,
           "aupr": float(average_precision_score(y, s)) if y.any() else np.nan,
           "auroc_norm": auroc(y, paper["normalised"]), "f1_paper": paper["f1"], "thr_paper": paper["threshold"],
           "threshold": threshold,
           "precision_deploy": float(precision_score(y, alarms, zero_division=0.0)),
           "recall_deploy": float(recall_score(y, alarms, zero_division=0.0)),
           "f1_deploy": float(f1_score(y, alarms, zero_division=0.0)),
           "delay_s": float(delays.mean()) if delays.notna().any() else np.nan,
           "videos_detected": int(delays.notna().sum()), "anomalous_videos": int(len(delays)),
           "false_alarms_per_min": false_alarms_per_min(alarms, y, v, clips.end_s - clips.start_s)}
    if threshold_k is not None:
        out["f1_deploy_k"] = float(f1_score(y, s > threshold_k, zero_division=0.0))
    # what chance and a scorer that knows only time get on the same rows
    p = float(y.mean()) if len(y) else np.nan
    start = clips.start_s.to_numpy(float)
    out.update({"prevalence": p,  # the anomalous fraction: the AUPR of a random scorer
                "f1_flag_all": 2 * p / (1 + p) if p == p else np.nan,  # the F1 of flagging every clip
                "auroc_clip_time": auroc(y, start)})  # the clip's start time as the score
    if "clip" in clips:
        k = clips["clip"].to_numpy()
        out["auroc_matched"], out["n_matched_anomalous"] = matched_auroc(s, y, v, k)
        out["auroc_matched_clip_time"] = matched_auroc(start, y, v, k)[0]
        out["aupr_matched"] = matched_aupr(s, y, v, k)  # chance 0.5
        ev = event_metrics(alarms, clips)
        out.update({k_: ev[k_] for k_ in ("detection_rate", "median_delay_s", "false_events_per_min",
                                          "event_precision", "event_recall")})
    if "action" in clips:  # the phase: the clip's action (its place in the task script)
        out["auroc_phase"], out["n_phase_anomalous"] = matched_auroc(s, y, v, clips["action"].to_numpy())
        out["auroc_phase_clip_time"] = matched_auroc(start, y, v, clips["action"].to_numpy())[0]
    return out
