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


def detection_delays(alarms, labels, videos, end_s, onset_s) -> pd.Series:
    """Per anomalous video: seconds from the onset to the first alarm at or after it (the end of the
    first alarmed clip that reaches past the onset: a clip's decision is known when it completes).
    NaN where no such alarm."""
    df = pd.DataFrame({"a": np.asarray(alarms, bool), "y": np.asarray(labels, bool), "v": videos,
                       "end": np.asarray(end_s, float), "onset": np.asarray(onset_s, float)})
    out = {}
    for v, g in df.groupby("v", sort=False):
        if not g.y.any():
            continue
        onset = g.onset.iloc[0] if np.isfinite(g.onset.iloc[0]) else g.end[g.y].min()
        hit = g[g.a & (g.end > onset)]
        out[v] = float(hit.end.min() - onset) if len(hit) else np.nan
    return pd.Series(out, dtype=float)


def false_alarms_per_min(alarms, labels, videos, durations_s) -> float:
    """Alarmed clips per minute of normal test video (videos without any anomalous clip)."""
    df = pd.DataFrame({"a": np.asarray(alarms, bool), "y": np.asarray(labels, bool), "v": videos,
                       "d": np.asarray(durations_s, float)})
    normal = df.groupby("v").filter(lambda g: not g.y.any())
    if normal.empty:
        return np.nan
    return float(normal.a.sum() / (normal.d.sum() / 60.0))


def time_matched_auroc(scores, labels, videos, index) -> tuple[float, int]:
    """AUROC of the anomalous clips against clips of normal videos (videos without an anomalous clip) at the
    same clip index, ties counting 1/2: a score that knows only where in the recording a clip sits gets 0.5.
    (Labels run from the onset to the end of a recording, so on the paper's set the clip's time alone
    ranks anomalies high.) Returns (AUROC, anomalous clips that had a normal clip at their index)."""
    df = pd.DataFrame({"s": np.asarray(scores, float), "y": np.asarray(labels, bool), "v": np.asarray(videos),
                       "k": np.asarray(index)})
    neg = df[~df.groupby("v").y.transform("any")]
    neg_by_index = {k: g.s.to_numpy() for k, g in neg.groupby("k")}
    num, pairs, matched = 0.0, 0, 0
    for k, g in df[df.y].groupby("k"):
        n = neg_by_index.get(k)
        if n is None:
            continue
        p = g.s.to_numpy()
        num += float((p[:, None] > n[None, :]).sum() + 0.5 * (p[:, None] == n[None, :]).sum())
        pairs += len(p) * len(n)
        matched += len(p)
    return (num / pairs if pairs else np.nan), matched


def _auroc(y, s) -> float:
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
    draws = np.random.default_rng(seed).integers(0, g, (n, g))
    w = np.zeros((n, g))
    np.add.at(w, (np.arange(n)[:, None], draws), 1.0)  # per resample, how often each video was drawn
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
           "auroc": _auroc(y, s), "auroc_lo": lo, "auroc_hi": hi,
           "aupr": float(average_precision_score(y, s)) if y.any() else np.nan,
           "auroc_norm": _auroc(y, paper["normalised"]), "f1_paper": paper["f1"], "thr_paper": paper["threshold"],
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
                "auroc_clip_time": _auroc(y, start)})  # the clip's start time as the score
    if "clip" in clips:
        k = clips["clip"].to_numpy()
        out["auroc_matched"], out["n_matched_anomalous"] = time_matched_auroc(s, y, v, k)
        out["auroc_matched_clip_time"] = time_matched_auroc(start, y, v, k)[0]
    return out
