"""Thresholds with a stated false-alarm rate: split-conformal p-values and a k-of-n alarm rule.

- p-value of a score s against the calibration scores C of normal clips (held out from training):
  p = (1 + #{c in C : c >= s}) / (|C| + 1). For a normal clip exchangeable with C, P(p <= a) <= a.
- alarm: at least k of the last n clips have p <= alpha. One alarm *event* is a run of consecutive
  alarmed decisions; the false-alarm rate is events per minute of normal video.
- the rule (alpha, k, n) is chosen on the calibration videos themselves, each video's p-values taken
  against the other videos' scores (leave one video out), so the rule is never judged on the scores that
  define its p-values. Among the rules whose rate stays within the target, the one that decides fastest
  (smallest k), then the most sensitive (largest alpha), then the shortest window. Only levels alpha a
  p-value can reach leaving one video out count (a rule that cannot fire on calibration proves nothing).
- per phase (optional, a state-based threshold as in Park et al. 2018): the p-value of a clip whose online-
  decoded action is a is taken against the calibration clips decoded as a (Mondrian conformal: valid within
  each phase), when at least `min_per_phase` of them exist, else against all of them.
The calibration holds a few minutes of video: a rate of 0 events in T minutes has a 95 % upper bound of
3/T per minute (`events.upper_rate`), far above a target of 1 per 10 minutes. Test participants measure it."""
from __future__ import annotations

from dataclasses import asdict, dataclass

import numpy as np

from ..events import count, upper_rate

ALPHAS = (0.001, 0.002, 0.005, 0.01, 0.02, 0.05, 0.1, 0.2)
WINDOWS = ((1, 1), (2, 2), (2, 3), (3, 3), (3, 4), (4, 4), (4, 6), (5, 6), (6, 6), (6, 8), (8, 8))


def pvalues(calibration: np.ndarray, scores: np.ndarray) -> np.ndarray:
    """Conformal p-value of each score against the calibration scores (higher score = more anomalous)."""
    cal = np.sort(np.asarray(calibration, np.float64))
    if cal.size == 0:
        raise ValueError("conformal p-values need at least one calibration score")
    s = np.asarray(scores, np.float64)
    at_least = cal.size - np.searchsorted(cal, s, side="left")
    return (1.0 + at_least) / (cal.size + 1.0)


MIN_PER_PHASE = 20  # calibration clips a phase needs for a threshold of its own (else the pooled one)


class Calibration:
    """The sorted scores of normal calibration clips, pooled and (with `phases`) per phase."""

    def __init__(self, scores, phases=None, min_per_phase: int = MIN_PER_PHASE):
        s = np.asarray(scores, np.float64)
        if s.size == 0:
            raise ValueError("conformal p-values need at least one calibration score")
        self.pooled = np.sort(s)
        self.by_phase: dict = {}
        if phases is not None:
            ph = np.asarray(phases)
            if len(ph) != len(s):
                raise ValueError(f"{len(ph)} phases for {len(s)} calibration scores")
            for a in np.unique(ph):
                if (ph == a).sum() >= min_per_phase:
                    self.by_phase[a.item() if hasattr(a, "item") else a] = np.sort(s[ph == a])

    def pvalues(self, scores, phases=None) -> np.ndarray:
        s = np.asarray(scores, np.float64)
        if phases is None or not self.by_phase:
            return pvalues(self.pooled, s)
        ph = np.asarray(phases)
        out = pvalues(self.pooled, s)
        for a, cal in self.by_phase.items():
            m = ph == a
            if m.any():
                out[m] = pvalues(cal, s[m])
        return out

    def floor(self, phases=None) -> float:
        """The smallest p-value a clip can get (of the phases given, or pooled)."""
        if phases is None or not self.by_phase:
            return 1.0 / (self.pooled.size + 1)
        sizes = [self.by_phase[a].size if a in self.by_phase else self.pooled.size for a in set(np.asarray(phases).tolist())]
        return 1.0 / (max(sizes) + 1)


@dataclass(frozen=True)
class AlarmRule:
    alpha: float  # a clip is suspicious when its p-value <= alpha
    k: int        # alarm when at least k of
    n: int        # the last n clips are suspicious

    def alarms(self, p: np.ndarray) -> np.ndarray:
        """Alarm per decision of one stream of p-values (in time order)."""
        s = (np.asarray(p) <= self.alpha).astype(int)
        c = np.concatenate([[0], np.cumsum(s)])
        i = np.arange(1, len(s) + 1)
        return (c[i] - c[np.maximum(i - self.n, 0)]) >= self.k

    def to_dict(self) -> dict:
        return asdict(self)


class AlarmState:
    """The rule applied one decision at a time."""

    def __init__(self, rule: AlarmRule):
        self.rule, self.recent = rule, []

    def step(self, p: float) -> bool:
        self.recent = (self.recent + [p <= self.rule.alpha])[-self.rule.n:]
        return sum(self.recent) >= self.rule.k


class DetectorWindows:
    """The k-of-n state of one stream whose clips are scored by several detectors in turn (a modality falls
    silent, another detector takes over): each decision's window holds only the p-values of the consecutive
    decisions its own detector made, under that detector's rule. A window never mixes two detectors' p-values,
    which are calibrated on different scores. What the live monitor keeps."""

    def __init__(self):
        self.detector, self.state = None, None

    def step(self, detector: str, rule: AlarmRule, p: float) -> bool:
        if detector != self.detector:
            self.detector, self.state = detector, AlarmState(rule)
        return self.state.step(p)


def leave_one_out_pvalues(streams: list[np.ndarray], phases: list[np.ndarray] | None = None,
                          min_per_phase: int = MIN_PER_PHASE) -> tuple[list[np.ndarray], float]:
    """Each stream's p-values against the scores of every other stream (per phase with `phases`), and the
    level every stream can reach (the largest of their smallest possible p-values)."""
    if len(streams) < 2:
        raise ValueError("choosing the alarm rule needs at least 2 calibration videos")
    out, floor = [], 0.0
    for i, s in enumerate(streams):
        rest = np.concatenate([x for j, x in enumerate(streams) if j != i])
        if phases is None:
            cal, ph = Calibration(rest), None
        else:
            cal = Calibration(rest, np.concatenate([x for j, x in enumerate(phases) if j != i]), min_per_phase)
            ph = phases[i]
        out.append(cal.pvalues(s, ph))
        floor = max(floor, cal.floor(ph))
    return out, floor


def rule_rates(pstreams: list[np.ndarray], minutes: float, alphas=ALPHAS, windows=WINDOWS) -> list[dict]:
    """Every candidate rule's false-alarm events and rate on the streams."""
    rows = []
    for a in alphas:
        for k, n in windows:
            r = AlarmRule(float(a), k, n)
            ev = sum(count(r.alarms(p)) for p in pstreams)
            clips = sum(int(r.alarms(p).sum()) for p in pstreams)
            rows.append({**r.to_dict(), "events": ev, "per_min": ev / minutes if minutes else float("nan"),
                         "alarmed_clips": clips})
    return rows


def choose_rule(streams: list[np.ndarray], minutes: float, target_per_min: float,
                alphas=ALPHAS, windows=WINDOWS, phases: list[np.ndarray] | None = None,
                min_per_phase: int = MIN_PER_PHASE) -> tuple[AlarmRule, dict]:
    """(rule, summary): the fastest, then most sensitive rule whose leave-one-video-out false-alarm rate on
    the calibration streams (scores of normal videos, in time order; `phases`: each clip's phase, for
    per-phase p-values) is at most `target_per_min`."""
    if target_per_min <= 0:
        raise ValueError(f"the target false-alarm rate must be > 0 per minute, got {target_per_min}")
    loo, smallest = leave_one_out_pvalues(streams, phases, min_per_phase)
    alphas = [a for a in alphas if a >= smallest] or [smallest]  # a rule that can never fire says nothing
    rows = rule_rates(loo, minutes, alphas, windows)
    ok = [r for r in rows if r["per_min"] <= target_per_min]
    if not ok:  # nothing meets it: the strictest rule, said so
        best, met = min(rows, key=lambda r: (r["per_min"], r["alpha"], -r["k"])), False
    else:
        best, met = min(ok, key=lambda r: (r["k"], -r["alpha"], r["n"])), True
    rule = AlarmRule(best["alpha"], best["k"], best["n"])
    summary = {"target_per_min": target_per_min, "met_on_calibration": met, "calibration_events": best["events"],
               "calibration_minutes": minutes, "calibration_per_min": best["per_min"],
               "calibration_upper95_per_min": upper_rate(best["events"], minutes),
               "calibration_videos": len(streams), "calibration_clips": int(sum(len(s) for s in streams)),
               "candidates": len(rows), "per_phase": phases is not None}
    return rule, summary
