"""Video -> 15 FPS ticks by presentation timestamps -> fixed-length clips (from a file or a live stream)."""
from __future__ import annotations

import queue
import threading
from collections import deque
from dataclasses import dataclass
from pathlib import Path
from typing import Iterable, Iterator

import av
import numpy as np

# seconds: a frame stamped this close after a tick still counts as at the tick. Containers round
# timestamps (MKV and WebM to the millisecond), so a frame due exactly at a tick may read 0.5 ms late.
EPS = 2e-3


# FFmpeg's decoder threading: "SLICE" (PyAV's default) or "AUTO" (frame threads too). The same frames either way,
# bit for bit (tested). On the 2-core development machine frame threads made decoding the CPU default's clips
# slower (9.5 against 7.6 ms a clip over 5 alternating runs; bench/bench_ingest.py measures both): the default
# stays; a many-core machine may differ.
THREAD_TYPE = "SLICE"


class VideoError(ValueError):
    pass


@dataclass(frozen=True)
class ClipSpec:
    length: int = 32  # ticks per clip
    stride: int = 32  # ticks between clip starts
    fps: float = 15.0  # tick rate
    partial: str = "drop"  # a final shorter clip: "drop" it or "pad" it with its last frame

    @classmethod
    def from_params(cls, p: dict) -> "ClipSpec":
        return cls(p["clip_frames"], p["clip_stride"], float(p["fps"]), p["partial_clip"])


def iter_frames(path: Path) -> Iterator[tuple[float, av.VideoFrame]]:
    """(presentation time in s, undecoded-to-RGB frame) of the first video stream, any container, decoded with
    FFmpeg's `THREAD_TYPE` threading."""
    path = Path(path)
    try:
        with av.open(str(path)) as c:
            if not c.streams.video:
                raise VideoError(f"{path}: holds no video stream")
            s = c.streams.video[0]
            s.thread_type = THREAD_TYPE
            for f in c.decode(s):
                if f.pts is None:
                    continue
                yield float(f.pts * f.time_base), f
    except av.error.FFmpegError as e:
        raise VideoError(f"{path}: not a readable video ({e})") from e


def frame_times(path: Path) -> np.ndarray:
    """Presentation times of every decodable frame, sorted."""
    times = np.array([t for t, _ in iter_frames(path)], dtype=np.float64)
    if times.size == 0:
        raise VideoError(f"{path}: the video holds no decodable frames")
    return np.sort(times)


def resample(times: np.ndarray, fps: float) -> np.ndarray:
    """Source frame index shown at each tick t_k = t_0 + k/fps: the latest frame at or before it."""
    n = int(np.floor((times[-1] - times[0]) * fps + EPS)) + 1
    ticks = times[0] + np.arange(n) / fps
    return np.searchsorted(times, ticks + EPS, side="right") - 1


def clip_windows(n_ticks: int, spec: ClipSpec) -> list[np.ndarray]:
    """Tick indices of each clip; a padded final clip repeats its last tick."""
    out = [np.arange(s, s + spec.length) for s in range(0, n_ticks - spec.length + 1, spec.stride)]
    next_start = len(out) * spec.stride
    if spec.partial == "pad" and next_start < n_ticks:
        idx = np.arange(next_start, next_start + spec.length)
        out.append(np.minimum(idx, n_ticks - 1))
    return out


class ClipCutter:
    """Cuts clips out of a growing stream of (time, frame): push frames as they arrive, get each clip
    as soon as its last tick is known. Holds at most length + stride frames."""

    def __init__(self, spec: ClipSpec):
        self.spec = spec
        self.t0 = None
        self.k = 0  # next tick to assign
        self.prev = None
        self.buf: deque = deque()  # frames of ticks self.first .. self.k - 1
        self.first = 0  # tick index of buf[0]
        self.next_start = 0

    def _emit(self) -> Iterator[tuple[int, list]]:
        L, S = self.spec.length, self.spec.stride
        while self.k - self.next_start >= L:
            off = self.next_start - self.first
            yield self.next_start, [self.buf[off + i] for i in range(L)]
            self.next_start += S
            while self.first < min(self.next_start, self.k):
                self.buf.popleft()
                self.first += 1

    def push(self, t: float, frame) -> Iterator[tuple[int, list]]:
        """Feed one frame; yields (first tick, frames) for every clip completed by it."""
        if self.t0 is None:
            self.t0 = t
        while self.prev is not None and self.t0 + self.k / self.spec.fps + EPS < t:
            self._add(self.prev)
        self.prev = (t, frame)
        yield from self._emit()

    def _add(self, item) -> None:
        if self.k >= self.next_start or self.buf:
            self.buf.append(item[1])
        else:
            self.first += 1
        self.k += 1

    def flush(self) -> Iterator[tuple[int, list]]:
        """The end of the stream: the last frame's ticks, then a padded final clip if asked for."""
        if self.prev is not None:
            t_last = self.prev[0]
            while self.t0 + self.k / self.spec.fps <= t_last + EPS:
                self._add(self.prev)
        yield from self._emit()
        if self.spec.partial == "pad" and self.buf and self.next_start < self.k:
            frames = list(self.buf)[self.next_start - self.first:]
            yield self.next_start, frames + [frames[-1]] * (self.spec.length - len(frames))


def stream_clips(frames: Iterable[tuple[float, object]], spec: ClipSpec) -> Iterator[tuple[int, list]]:
    """Clips of a (time, frame) iterator that may still be growing (a camera, a live decode)."""
    cutter = ClipCutter(spec)
    for t, f in frames:
        yield from cutter.push(t, f)
    yield from cutter.flush()


def load_clip_frames(path: Path, clips: list[np.ndarray]) -> Iterator[np.ndarray]:
    """RGB uint8 (T, H, W, 3) for each clip (given source frame indices per clip, clips in time order).
    Decodes the video once, converts to RGB only the frames some clip needs, and keeps only the frames
    that clips still to come need (a long recording never sits in memory whole)."""
    needed = set(int(i) for c in clips for i in c)
    cache: dict[int, np.ndarray] = {}
    k = 0
    for rank, (_, f) in enumerate(iter_frames(path)):
        if rank in needed:
            cache[rank] = f.to_ndarray(format="rgb24")
        while k < len(clips) and int(clips[k].max()) <= rank:
            yield np.stack([cache[int(i)] for i in clips[k]])
            k += 1
            low = int(clips[k].min()) if k < len(clips) else rank + 1
            for i in [i for i in cache if i < low]:
                del cache[i]
        if k == len(clips):
            return
    if k < len(clips):
        raise VideoError(f"{path}: ends before frame {int(clips[k].max())} (did the video change since the clip "
                         "table was built?)")


class _Failed:
    def __init__(self, error: BaseException):
        self.error = error


_END = object()


def prefetch(items: Iterable, depth: int = 8) -> Iterator:
    """`items`, produced up to `depth` ahead by a background thread: decoding (FFmpeg and the RGB conversion
    release the GIL) runs while the caller computes. The same items in the same order; an exception in the
    producer is raised in the caller, at the item it stopped at. Stopping early (break, an error, the
    generator closed) stops the producer at its next item."""
    q: queue.Queue = queue.Queue(maxsize=max(1, depth))
    stop = threading.Event()

    def put(x) -> bool:
        while not stop.is_set():
            try:
                q.put(x, timeout=0.05)
                return True
            except queue.Full:
                continue
        return False

    def work():
        try:
            for x in items:
                if not put(x):
                    return
            put(_END)
        except BaseException as e:  # noqa: BLE001 - handed to the consumer, raised there
            put(_Failed(e))

    t = threading.Thread(target=work, name="madri-prefetch", daemon=True)
    t.start()
    try:
        while True:
            x = q.get()
            if x is _END:
                return
            if isinstance(x, _Failed):
                raise x.error
            yield x
    finally:
        stop.set()
        t.join()
