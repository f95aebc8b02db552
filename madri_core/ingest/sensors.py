"""Robot sensor windows from ROS 1 / ROS 2 bags (rosbags AnyReader): K temporal bins, max-pooled (`sensor_block`),
each channel's fast motion at the stream's own rate (`dynamics_block`), and the channels on a fine time grid
(`grid_block`: the joint torques and the arm's motion that `detectors.ExternalTorque` models).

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

from .. import resources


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
    if len(stamps) < 2 or bool((stamps[1:] > stamps[:-1]).all()):
        return stamps, values  # sorted and unique already (the usual bag): no copy
    order = np.argsort(stamps, kind="stable")
    stamps, values = stamps[order], values[order]
    # keep the last of each run of equal stamps
    keep = np.ones(len(stamps), bool)
    keep[:-1] = stamps[1:] != stamps[:-1]
    return stamps[keep], values[keep]


def _value(msg, field: str) -> np.ndarray:
    return np.atleast_1d(np.asarray(getattr(msg, field), dtype=np.float64))


def _stamp(msg, bag_ns: int) -> float:
    header = getattr(msg, "header", None)
    return header.stamp.sec + header.stamp.nanosec * 1e-9 if header is not None else bag_ns * 1e-9


def read_streams(bag: Path, channels: list[str]) -> list[Stream]:
    """One Stream per channel group, from the first alternative the bag carries.

    Memory: each stream's samples go into arrays sized from the bag's message counts, allocated once after
    `resources.require_memory` has seen what they and the sort in `_clean` will take (a bag too large for the
    machine stops there, before its messages are read)."""
    bag = Path(bag)
    if not bag.exists():
        raise SensorError(f"{bag}: the bag does not exist")
    groups = parse_channels(channels)
    try:
        with AnyReader([bag], default_typestore=get_typestore(Stores.ROS2_HUMBLE)) as reader:
            have = {}
            for c in reader.connections:
                have.setdefault(c.topic, []).append(c)
            if sum(c.msgcount for c in reader.connections) == 0:
                raise SensorError(f"{bag}: the bag holds no messages")
            chosen = []
            for alts in groups:
                pick = next(((t, f) for t, f in alts if t in have), None)
                if pick is None:
                    raise SensorError(f"{bag}: none of the topics {sorted(t for t, _ in alts)} is in the bag "
                                      f"(it has {sorted(have)})")
                chosen.append(pick)
            stamps, values, fill = _read_fields(bag, reader, have, chosen)
    except (SensorError, resources.ResourceError):
        raise
    except Exception as e:  # rosbags raises its own types for junk files; name the file
        raise SensorError(f"{bag}: not a readable ROS bag ({type(e).__name__}: {e})") from e
    streams = []
    for (topic, field) in chosen:
        n = fill[topic]
        s, v = _clean(stamps[topic][:n], values[(topic, field)][:n])
        streams.append(Stream(topic, field, s, v))
    return streams


def _field_widths(bag: Path, reader, have: dict, chosen: list) -> dict:
    """Each chosen (topic, field)'s width, from the topic's first message."""
    widths = {}
    for t in sorted({t for t, _ in chosen}):
        first = next(reader.messages(connections=have[t]), None)
        if first is None:
            raise SensorError(f"{bag}: topic {t} holds no messages")
        msg = reader.deserialize(first[2], first[0].msgtype)
        for topic, field in chosen:
            if topic == t:
                if not hasattr(msg, field):
                    raise SensorError(f"{bag}: {first[0].msgtype} on {t} has no field {field!r}")
                widths[(topic, field)] = _value(msg, field).shape[0]
    return widths


def _read_fields(bag: Path, reader, have: dict, chosen: list) -> tuple[dict, dict, dict]:
    """Every message of the chosen topics: stamps per topic, values per (topic, field) and how many were read,
    in arrays sized from the bag's index once `resources.require_memory` has seen them."""
    topics = sorted({t for t, _ in chosen})
    counts = {t: sum(c.msgcount for c in have[t]) for t in topics}
    widths = _field_widths(bag, reader, have, chosen)
    # the arrays, and as much again for _clean's sorted copies when the stamps come out of order
    need = sum(2 * counts[t] * (w + 2) * 8 for (t, _), w in widths.items())
    resources.require_memory(need, bag, f"reading {', '.join(f'{counts[t]:,} messages on {t}' for t in topics)}",
                             "Read fewer channels (sensor_channels), split the recording, or set "
                             "MADRI_MEMORY_LIMIT if the figure above is wrong.")
    stamps = {t: np.empty(counts[t]) for t in topics}
    values = {k: np.empty((counts[k[0]], w)) for k, w in widths.items()}
    fill = dict.fromkeys(topics, 0)
    fields = {t: [k for k in values if k[0] == t] for t in topics}
    for conn, bag_ns, raw in reader.messages(connections=[c for t in topics for c in have[t]]):
        t = conn.topic
        i = fill[t]
        if i == len(stamps[t]):  # more messages than the bag's index counted
            stamps[t] = np.resize(stamps[t], 2 * i + 1)
            for k in fields[t]:
                values[k] = np.resize(values[k], (2 * i + 1, widths[k]))
        msg = reader.deserialize(raw, conn.msgtype)
        stamps[t][i] = _stamp(msg, bag_ns)
        for k in fields[t]:
            v = _value(msg, k[1])
            if v.shape[0] != widths[k]:
                raise SensorError(f"{bag}: {t}:{k[1]} changes length between messages "
                                  f"({widths[k]} in the first, {v.shape[0]} in message {i})")
            values[k][i] = v
        fill[t] = i + 1
    return stamps, values, fill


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
                # only samples at most max_gap_s old can be carried (a margin for rounding; the test below decides)
                since = int(np.searchsorted(s.stamps, edges[b + 1] - max_gap_s - 1e-6, side="left"))
                for c in np.flatnonzero(missing):
                    prev = np.flatnonzero(~np.isnan(s.values[since:upto, c])) + since
                    if len(prev) and edges[b + 1] - s.stamps[prev[-1]] <= max_gap_s:
                        out[b, c] = s.values[prev[-1], c]
        cols.append(out)
    block = np.concatenate(cols, axis=1)
    return block.reshape(-1).astype(np.float32), bool(np.isfinite(block).all())


# the sensors at their own rate: windows in seconds, so a 30 Hz bag and a 1 kHz one describe the same motion alike
DYNAMICS_SMOOTH_S = 0.3  # the moving average a sample is compared with (arm motions take a second or more)
DYNAMICS_LAG_S = 0.1     # the lag of a step
DYNAMICS_FEATURES = 2    # per channel: the residual's RMS, the peak step


def dynamics_block(streams: list[Stream], t0: float, t1: float, smooth_s: float = DYNAMICS_SMOOTH_S,
                   lag_s: float = DYNAMICS_LAG_S) -> tuple[np.ndarray, bool]:
    """Each channel's fast motion in the window [t0, t1) at the stream's own rate, where max-pooled bins see
    only levels (which the arm's pose and a drifting torque offset dominate): per stream, the root mean square
    of x - its centred moving average over `smooth_s` (vibration, an impact, a slip: what a slow motion cannot
    do; a mean, not a peak, so one outlying sample does not decide) of each channel, then the peak of
    |x(t + lag_s) - x(t)| (a step: a load lost, fingers closing). Only samples inside the window count (the
    monitor has no others); a channel with fewer than 3 valid samples there is NaN, and the block incomplete."""
    cols = []
    for s in streams:
        lo, hi = np.searchsorted(s.stamps, [t0, t1], side="left")
        T, V = s.stamps[lo:hi], s.values[lo:hi]
        res, step = np.full(V.shape[1], np.nan), np.full(V.shape[1], np.nan)
        for c in range(V.shape[1]):
            ok = ~np.isnan(V[:, c])
            t, x = T[ok], V[ok, c]
            if len(x) < 3:
                continue
            a = np.searchsorted(t, t - smooth_s / 2, side="left")
            b = np.searchsorted(t, t + smooth_s / 2, side="right")
            cs = np.concatenate([[0.0], np.cumsum(x)])
            inner = (t - smooth_s / 2 >= t[0]) & (t + smooth_s / 2 <= t[-1])  # a whole smoothing window of data
            if not inner.any():
                inner = np.ones(len(x), bool)
            res[c] = np.sqrt(np.mean((x - (cs[b] - cs[a]) / (b - a))[inner] ** 2))
            has = t + lag_s <= t[-1]  # the value lag_s later, interpolated between the samples around it
            step[c] = np.abs(np.interp(t[has] + lag_s, t, x) - x[has]).max() if has.any() else 0.0
        cols += [res, step]
    block = np.concatenate(cols) if cols else np.zeros(0)
    return block.astype(np.float32), bool(len(block) and np.isfinite(block).all())


def dynamics_groups(block: np.ndarray, widths: list[int]) -> list[np.ndarray]:
    """The (clips, 2 x channels) dynamics block split into one block per channel group (`dynamics_block`
    lays out each stream's residuals, then its steps)."""
    block = np.asarray(block)
    if DYNAMICS_FEATURES * sum(widths) != block.shape[1]:
        raise ValueError(f"channel widths {widths} do not match the dynamics block's {block.shape[1]} columns")
    edges = np.cumsum([0, *(DYNAMICS_FEATURES * w for w in widths)])
    return [block[:, a:b] for a, b in zip(edges[:-1], edges[1:])]


def group_blocks(block: np.ndarray, widths: list[int], bins: int) -> list[np.ndarray]:
    """The (clips, bins x channels) sensor block split into one (clips, bins x width) block per channel group of
    `sensor_channels` (bin-major, as `sensor_block` lays each out): what `sensor_block` gives each group's
    stream on its own, so a group that published stays whole when another went silent."""
    block = np.asarray(block)
    if sum(widths) * bins != block.shape[1]:
        raise ValueError(f"channel widths {widths} x {bins} bins do not match the sensor block's {block.shape[1]} columns")
    B = block.reshape(len(block), bins, sum(widths))
    edges = np.cumsum([0, *widths])
    return [B[:, :, a:b].reshape(len(block), -1) for a, b in zip(edges[:-1], edges[1:])]


MOTION_POINTS = 64  # grid points a clip's `effort` and `motion` blocks take (30 Hz over a 2.13 s clip: about every sample)


def grid_block(streams: list[Stream], t0: float, t1: float, points: int = MOTION_POINTS, max_gap_s: float = 0.5,
               rates: bool = False) -> tuple[np.ndarray, bool]:
    """Each channel at `points` evenly spaced instants of the window [t0, t1) (the centres of equal stretches),
    linearly interpolated between the window's samples at the stream's own rate; with `rates`, also each
    channel's time derivative there (central differences of the window's samples). Laid out time-major:
    (points, [every channel's values, then every channel's rates]) flattened. Only samples inside the window
    count (the monitor has no others). An instant further than `max_gap_s` from a valid sample of its channel
    is NaN, and the block incomplete: the arm's topics stopped, and the watchdog speaks for them."""
    grid = t0 + (np.arange(points) + 0.5) * (t1 - t0) / points
    values, slopes = [], []
    for s in streams:
        lo, hi = np.searchsorted(s.stamps, [t0, t1], side="left")
        T, V = s.stamps[lo:hi], s.values[lo:hi]
        for c in range(V.shape[1]):
            ok = ~np.isnan(V[:, c])
            t, x = T[ok], V[ok, c]
            if len(x) < 2:
                values.append(np.full(points, np.nan))
                slopes.append(np.full(points, np.nan))
                continue
            far = np.abs(grid[:, None] - t[None, :]).min(1) > max_gap_s
            v = np.interp(grid, t, x)
            d = np.interp(grid, t, np.gradient(x, t))
            v[far], d[far] = np.nan, np.nan
            values.append(v)
            slopes.append(d)
    cols = values + (slopes if rates else [])
    block = np.column_stack(cols) if cols else np.zeros((points, 0))
    block = block.reshape(-1).astype(np.float32)
    return block, bool(len(block) and np.isfinite(block).all())


GRID_BLOCKS = ("effort", "motion")  # the blocks on a fine time grid


def grid_blocks(streams: list[Stream] | None, t0: float, t1: float, points: int, max_gap_s: float) -> tuple:
    """(effort, motion) of the window [t0, t1): the torque stream (the first) and the motion-input ones (the
    others, with their rates) on `points` instants (`grid_block`); (None, None) without streams."""
    if streams is None:
        return None, None
    return (grid_block(streams[:1], t0, t1, points, max_gap_s)[0],
            grid_block(streams[1:], t0, t1, points, max_gap_s, rates=True)[0])
