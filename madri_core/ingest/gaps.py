"""Silence as evidence: the longest time a stream went without a message, per clip.

A robot that stops publishing is the loudest signal there is (a safety stop halts the arm's topics while the
camera goes on), so every stream a detector is trained with — the video's frames, each bag channel of
`sensor_channels`, the scene graph — gets a watchdog value per clip: the longest gap between its messages that
the clip's end can see, counting the time since the last message before the clip started. It is what a
watchdog knows at the clip's end, offline and live alike; the `silence` block of the clip table holds one
column per stream (NaN where the recording has no such stream at all), and `detectors.FusedDetector` turns
each column into a p-value against the gaps of normal recordings."""
from __future__ import annotations

import numpy as np


def silence_columns(sensor_channels: list[str]) -> list[str]:
    """The streams of the `silence` block, in column order: video, each sensor channel group, scene graph."""
    return ["video", *(f"sensor:{spec.split('|')[0]}" for spec in sensor_channels), "scene_graph"]


def longest_gap(stamps: np.ndarray, t0: float, t1: float) -> float:
    """Seconds of the longest stretch of [t0, t1] without a message of the sorted `stamps`, where a stretch
    that began before t0 counts from the last message before it (a stream that never published before t1:
    the whole window)."""
    stamps = np.asarray(stamps, np.float64)
    lo = int(np.searchsorted(stamps, t0, side="right"))  # stamps[:lo] <= t0
    hi = int(np.searchsorted(stamps, t1, side="right"))  # stamps[lo:hi] in (t0, t1]
    first = stamps[lo - 1] if lo > 0 else t0
    points = np.concatenate([[first], stamps[lo:hi], [t1]])
    return float(np.diff(points).max())
