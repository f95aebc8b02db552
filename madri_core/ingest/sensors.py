"""Robot sensor windows from ROS 1 / ROS 2 bags (rosbags AnyReader): K temporal bins, max-pooled.

Rules, in order, for each stream (one topic:field):
  1. samples are ordered by their header stamp (the bag's receive time when a message has no header);
  2. duplicated stamps keep the last sample;
  3. NaN is missing, never pooled (and never turned into zero);
  4. a bin with no valid sample carries the last valid value when it is at most `max_gap_s` older than
     the bin's end; otherwise the bin is missing (NaN) and the clip is marked incomplete.
Stamps decide the windows only; they are never pooled as data."""
from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import numpy as np
from rosbags.highlevel import AnyReader
from rosbags.typesys import Stores, get_typestore


class SensorError(ValueError):
    pass


@dataclass
class Stream:
    topic: str
    field: str
    stamps: np.ndarray  # (N,) seconds on the recording clock, sorted, unique
    values: np.ndarray  # (N, C) float64, NaN = missing

    @property
    def names(self) -> list[str]:
        return [f"{self.topic}:{self.field}[{i}]" for i in range(self.values.shape[1])]


def parse_channels(specs: list[str]) -> list[list[tuple[str, str]]]:
    """["topic:field|topic:field", ...] -> alternatives per channel group."""
    out = []
    for spec in specs:
        alts = []
        for alt in spec.split("|"):
            topic, sep, field = alt.strip().rpartition(":")
            if not sep or not topic or not field:
                raise SensorError(f"sensor channel {alt!r} is not of the form /topic:field")
            alts.append((topic, field))
        out.append(alts)
    return out


def _clean(stamps: np.ndarray, values: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    order = np.argsort(stamps, kind="stable")
    stamps, values = stamps[order], values[order]
    # keep the last of each run of equal stamps
    keep = np.ones(len(stamps), bool)
    keep[:-1] = stamps[1:] != stamps[:-1]
    return stamps[keep], values[keep]


def read_streams(bag: Path, channels: list[str]) -> list[Stream]:
    """One Stream per channel group, from the first alternative the bag carries."""
    bag = Path(bag)
    if not bag.exists():
        raise SensorError(f"{bag}: the bag does not exist")
    groups = parse_channels(channels)
    try:
        with AnyReader([bag], default_typestore=get_typestore(Stores.ROS2_HUMBLE)) as reader:
            conns = reader.connections
            if not conns or sum(c.msgcount for c in conns) == 0:
                raise SensorError(f"{bag}: the bag holds no messages")
            have = {c.topic: c for c in conns}
            chosen = []
            for alts in groups:
                pick = next(((t, f) for t, f in alts if t in have), None)
                if pick is None:
                    raise SensorError(f"{bag}: none of the topics {[t for t, _ in alts]} is in the bag "
                                      f"(it has {sorted(have)})")
                chosen.append(pick)
            data = {pick: ([], []) for pick in chosen}
            wanted = [have[t] for t in sorted({t for t, _ in chosen})]
            for conn, bag_ns, raw in reader.messages(connections=wanted):
                msg = reader.deserialize(raw, conn.msgtype)
                header = getattr(msg, "header", None)
                t = header.stamp.sec + header.stamp.nanosec * 1e-9 if header is not None else bag_ns * 1e-9
                for (topic, field), (ts, vs) in data.items():
                    if topic != conn.topic:
                        continue
                    if not hasattr(msg, field):
                        raise SensorError(f"{bag}: {conn.msgtype} on {topic} has no field {field!r}")
                    ts.append(t)
                    vs.append(np.atleast_1d(np.asarray(getattr(msg, field), dtype=np.float64)))
    except SensorError:
        raise
    except Exception as e:  # rosbags raises its own types for junk files; name the file
        raise SensorError(f"{bag}: not a readable ROS bag ({type(e).__name__}: {e})") from e
    streams = []
    for (topic, field), (ts, vs) in data.items():
        if not ts:
            raise SensorError(f"{bag}: topic {topic} holds no messages")
        widths = {v.shape[0] for v in vs}
        if len(widths) != 1:
            raise SensorError(f"{bag}: {topic}:{field} changes length between messages ({sorted(widths)})")
        s, v = _clean(np.asarray(ts), np.stack(vs))
        streams.append(Stream(topic, field, s, v))
    return streams


def time_range(streams: list[Stream]) -> tuple[float, float]:
    return min(s.stamps[0] for s in streams), max(s.stamps[-1] for s in streams)


def sensor_block(streams: list[Stream], t0: float, t1: float, bins: int = 8,
                 max_gap_s: float = 0.5) -> tuple[np.ndarray, bool]:
    """(bins x channels values flattened bin-major, complete?) for the window [t0, t1)."""
    edges = np.linspace(t0, t1, bins + 1)
    cols = []
    for s in streams:
        out = np.full((bins, s.values.shape[1]), np.nan)
        lo = np.searchsorted(s.stamps, edges[:-1], side="left")
        hi = np.searchsorted(s.stamps, edges[1:], side="left")
        for b in range(bins):
            seg = s.values[lo[b]:hi[b]]
            if len(seg):
                with np.errstate(all="ignore"):
                    valid = ~np.isnan(seg)
                    m = np.where(valid, seg, -np.inf).max(axis=0)
                out[b] = np.where(valid.any(axis=0), m, np.nan)
            missing = np.isnan(out[b])
            if missing.any():  # carry the last valid value across a short gap
                upto = hi[b]
                for c in np.flatnonzero(missing):
                    prev = np.flatnonzero(~np.isnan(s.values[:upto, c]))
                    if len(prev) and edges[b + 1] - s.stamps[prev[-1]] <= max_gap_s:
                        out[b, c] = s.values[prev[-1], c]
        cols.append(out)
    block = np.concatenate(cols, axis=1)
    return block.reshape(-1).astype(np.float32), bool(np.isfinite(block).all())
