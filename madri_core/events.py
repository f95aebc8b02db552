"""Alarm events: one definition for the offline metrics, the live monitor, `monitor-eval`, the calibration of the
alarm rule and the study, so that they cannot disagree.

- An **event** is a run of consecutive alarmed decisions of one recording (an operator is alerted once).
- A decision **reaches past the onset** when its clip ends after the failure's onset (a clip's decision is known
  when the clip completes). A recording without an onset (normal) has none.
- A failure is **detected** when an alarmed decision reaches past its onset; the **delay** is from the onset to
  the end of the first such clip.
- An event is **false** when its first decision ends at or before the onset (every event of a normal
  recording); the false-alarm events of a recording are the events among its decisions before the onset.
- A rate of events per minute comes with its exact one-sided 95 % Poisson bound (`upper_rate`).

`Events` applies the same rules to a whole clip table at once (the threshold curve calls it hundreds of times);
the offline onset of a labelled clip table is the recorded onset, else the end of its first anomalous clip.
"""
from __future__ import annotations

import numpy as np
import pandas as pd


def starts(alarms) -> np.ndarray:
    """True at the first decision of each event (alarms in time order)."""
    a = np.asarray(alarms, bool)
    return a & ~np.r_[False, a[:-1]]


def count(alarms) -> int:
    """The number of events: runs of consecutive alarmed decisions."""
    return int(starts(alarms).sum())


def past_onset(end_s, onset_s: float) -> np.ndarray:
    """Per decision: whether its clip ends after the onset (never, without an onset)."""
    end = np.asarray(end_s, float)
    return end > onset_s if np.isfinite(onset_s) else np.zeros(len(end), bool)


def recording(alarms, end_s, onset_s: float) -> dict:
    """One recording's decisions in time order: its false-alarm events (before the onset, or all of a normal
    recording), whether the failure was detected and the delay (NaN when not)."""
    a, end = np.asarray(alarms, bool), np.asarray(end_s, float)
    past = past_onset(end, onset_s)
    hits = a & past
    return {"false_alarms": count(a[~past]), "detected": bool(hits.any()),
            "delay_s": float(end[hits][0] - onset_s) if hits.any() else np.nan}


def is_false(end_s: float, onset_s: float) -> bool:
    """Whether an event whose first decision's clip ends at `end_s` is a false alarm."""
    return bool(not np.isfinite(onset_s) or end_s <= onset_s)


def upper_rate(n_events: int, minutes: float) -> float:
    """One-sided 95 % upper bound on a Poisson rate per minute (exact, chi-square)."""
    from scipy.stats import chi2
    return float(chi2.ppf(0.95, 2 * (n_events + 1)) / 2 / minutes) if minutes > 0 else float("inf")


def target_verdict(n_events: int, minutes: float, target_per_min: float) -> str:
    """What `n_events` false-alarm events in `minutes` of normal video show about a target rate: "met" when the
    one-sided 95 % upper bound is at most the target (0 events need 30 minutes for 0.1 per minute), "consistent"
    when only the point estimate is, "above" when the estimate exceeds it."""
    rate = n_events / minutes if minutes > 0 else float("inf")
    if upper_rate(n_events, minutes) <= target_per_min:
        return "met"
    return "consistent" if rate <= target_per_min else "above"


class Events:
    """The events of one clip table at any threshold, vectorised: the rules above for every video at once
    (clips in order within each video; a gap in a video's clip numbers ends a run)."""

    def __init__(self, clips: pd.DataFrame):
        ep, self.episodes = pd.factorize(clips.episode.to_numpy())
        self.order = np.lexsort((clips["clip"].to_numpy(), ep))
        self.ep = ep[self.order]
        self.clip = clips["clip"].to_numpy()[self.order]
        self.end = clips.end_s.to_numpy(float)[self.order]
        self.start = clips.start_s.to_numpy(float)[self.order]
        y = clips.anomaly.to_numpy(bool)[self.order]
        g = len(self.episodes)
        self.anomalous = np.zeros(g, bool)
        np.logical_or.at(self.anomalous, self.ep, y)
        onset = pd.Series(clips.onset_s.to_numpy(float)[self.order]).groupby(self.ep).first().reindex(range(g)).to_numpy()
        first_end = np.full(g, np.inf)
        np.minimum.at(first_end, self.ep[y], self.end[y])
        self.onset = np.where(self.anomalous, np.where(np.isfinite(onset), onset, first_end), np.nan)
        normal = ~self.anomalous[self.ep]
        self.normal_min = float((self.end - self.start)[normal].sum() / 60.0)
        self.new_run = np.r_[True, (self.ep[1:] != self.ep[:-1]) | (np.diff(self.clip) != 1)]

    def _starts(self, a: np.ndarray) -> np.ndarray:
        return a & (self.new_run | ~np.r_[False, a[:-1]])

    def _past(self, a: np.ndarray) -> np.ndarray:
        onset = self.onset[self.ep]
        return a & np.isfinite(onset) & (self.end > np.nan_to_num(onset, nan=np.inf))

    def table(self, alarms) -> pd.DataFrame:
        """One row per event: episode, start_s, end_s, clips, true (it reaches past its video's onset)."""
        a = np.asarray(alarms, bool)[self.order]
        eid = np.cumsum(self._starts(a)) - 1
        idx = np.flatnonzero(a)
        if not len(idx):
            return pd.DataFrame(columns=["episode", "start_s", "end_s", "clips", "true"])
        ev = pd.DataFrame({"e": eid[idx], "ep": self.ep[idx], "start": self.start[idx], "end": self.end[idx]})
        ev = ev.groupby("e").agg(ep=("ep", "first"), start_s=("start", "min"), end_s=("end", "max"), clips=("ep", "size"))
        onset = self.onset[ev.ep.to_numpy()]
        return pd.DataFrame({"episode": self.episodes[ev.ep.to_numpy()], "start_s": ev.start_s.to_numpy(),
                             "end_s": ev.end_s.to_numpy(), "clips": ev.clips.to_numpy(),
                             "true": np.isfinite(onset) & (ev.end_s.to_numpy() > np.nan_to_num(onset, nan=np.inf))})

    def metrics(self, alarms) -> dict:
        """Video-level detection at one threshold: anomalous videos detected, the median delay, false events per
        minute of normal video (videos without an anomalous clip), event precision (true events / events) and
        recall (detected / anomalous videos)."""
        a = np.asarray(alarms, bool)[self.order]
        st = self._starts(a)
        eid = np.cumsum(st) - 1
        n_ev = int(st.sum())
        past = self._past(a)
        true_ev = np.zeros(max(n_ev, 1), bool)
        true_ev[eid[past]] = True  # an event is true when any of its clips reaches past the onset
        first = np.full(len(self.episodes), np.inf)
        np.minimum.at(first, self.ep[past], self.end[past])
        delays = (first - self.onset)[self.anomalous]
        detected = np.isfinite(delays)
        n_anom = int(self.anomalous.sum())
        false_normal = int((st & ~self.anomalous[self.ep]).sum())
        return {"anomalous_videos": n_anom, "videos_detected": int(detected.sum()),
                "detection_rate": float(detected.mean()) if n_anom else np.nan,
                "median_delay_s": float(np.median(delays[detected])) if detected.any() else np.nan,
                "false_events_per_min": false_normal / self.normal_min if self.normal_min > 0 else np.nan,
                "event_precision": float(true_ev[:n_ev].mean()) if n_ev else np.nan,
                "event_recall": float(detected.mean()) if n_anom else np.nan, "events": n_ev}


def detection_delays(alarms, labels, videos, end_s, onset_s) -> pd.Series:
    """Per anomalous video (one with an anomalous clip): seconds from the onset (the recorded one, else the end
    of its first anomalous clip) to the end of the first alarmed clip past it; NaN where none."""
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


def alarm_events(alarms, clips: pd.DataFrame) -> pd.DataFrame:
    """The alarm events of a clip table (see `Events`)."""
    return Events(clips).table(alarms)


def event_metrics(alarms, clips: pd.DataFrame) -> dict:
    """Video-level detection of a clip table at one threshold (`Events.metrics`)."""
    return Events(clips).metrics(alarms)


def event_curve(scores, clips: pd.DataFrame, thresholds=None, n: int = 40) -> pd.DataFrame:
    """`event_metrics` as the threshold moves (default: `n` quantiles of the scores of normal videos, from
    the median up, and one above the largest score): the false-alarm / detection / delay trade-off."""
    s = np.asarray(scores, float)
    if thresholds is None:
        anomalous = clips.groupby("episode").anomaly.transform("any").to_numpy(bool)
        ref = s[~anomalous] if (~anomalous).any() else s
        thresholds = np.unique(np.r_[np.quantile(ref, np.linspace(0.5, 1.0, n)), s.max() + 1e-9])
    ev = Events(clips)
    return pd.DataFrame([{"threshold": float(t), **ev.metrics(s > t)} for t in thresholds])
