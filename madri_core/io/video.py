"""Video files through PyAV (torchvision 0.29 has no video decoding)."""
from __future__ import annotations

from fractions import Fraction
from pathlib import Path

import av
import numpy as np


class VideoWriter:
    """H.264 MP4 at a constant frame rate; frames are H x W x 3 uint8 RGB."""

    def __init__(self, path: Path, fps: int, width: int, height: int, crf: int = 20):
        if width % 2 or height % 2:
            raise ValueError(f"{path}: H.264 with yuv420p needs even sizes, got {width}x{height}")
        self.path = Path(path)
        self.container = av.open(str(self.path), mode="w")
        self.stream = self.container.add_stream("libx264", rate=fps)
        self.stream.width, self.stream.height = width, height
        self.stream.pix_fmt = "yuv420p"
        self.stream.time_base = Fraction(1, fps)
        # one thread: the same frames give the same bytes
        self.stream.codec_context.thread_count = 1
        self.stream.options = {"crf": str(crf), "preset": "veryfast", "threads": "1"}
        self.n = 0

    def write(self, rgb: np.ndarray) -> None:
        frame = av.VideoFrame.from_ndarray(np.ascontiguousarray(rgb), format="rgb24")
        frame.pts = self.n
        for packet in self.stream.encode(frame):
            self.container.mux(packet)
        self.n += 1

    def close(self) -> None:
        for packet in self.stream.encode():
            self.container.mux(packet)
        self.container.close()


def probe(path: Path) -> dict:
    """Frame count, frame rate and duration of the first video stream, by decoding it."""
    try:
        with av.open(str(path)) as c:
            s = c.streams.video[0]
            times = [float(f.pts * f.time_base) for f in c.decode(s)]
            rate = float(s.average_rate) if s.average_rate else None
    except (av.error.FFmpegError, IndexError) as e:
        raise ValueError(f"{path}: not a readable video ({e})") from e
    if not times:
        raise ValueError(f"{path}: the video holds no frames")
    return {"frames": len(times), "fps": rate, "first_s": times[0], "last_s": times[-1],
            "duration_s": len(times) / rate if rate else None, "times": times}


def read_frames(path: Path, indices=None) -> list[np.ndarray]:
    """Decoded RGB frames (all, or those whose index is in `indices`)."""
    wanted = None if indices is None else set(int(i) for i in indices)
    out = []
    with av.open(str(path)) as c:
        for i, f in enumerate(c.decode(video=0)):
            if wanted is None or i in wanted:
                out.append(f.to_ndarray(format="rgb24"))
            if wanted is not None and i >= max(wanted):
                break
    return out
