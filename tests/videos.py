"""Small videos the tests make: every frame shows its own index as two flat grey levels
(top half: index mod 60, bottom half: index // 60)."""
from __future__ import annotations

from fractions import Fraction
from pathlib import Path

import av
import numpy as np

LEVEL = 4  # grey levels between consecutive digits


def level(d: int) -> int:
    return 8 + LEVEL * d


def index_of(frame: np.ndarray) -> int:
    h = frame.shape[0]
    top = int(round((float(frame[: h // 2 - 4].mean()) - 8) / LEVEL))
    bottom = int(round((float(frame[h // 2 + 4:].mean()) - 8) / LEVEL))
    return top + 60 * bottom


def write_video(path: Path, times_s, codec: str = "libx264", size=(64, 48), time_base=Fraction(1, 1000)) -> Path:
    """One frame per presentation time in `times_s` (any spacing: constant or variable rate)."""
    w, h = size
    with av.open(str(path), mode="w") as c:
        s = c.add_stream(codec, rate=30)
        s.width, s.height = w, h
        s.pix_fmt = "yuv420p"
        s.time_base = time_base
        s.codec_context.time_base = time_base
        if codec == "libx264":
            s.options = {"crf": "10", "bf": "0"}
        elif codec == "libvpx-vp9":
            s.options = {"lossless": "1"}
        else:
            s.bit_rate = 4_000_000
        for i, t in enumerate(times_s):
            img = np.full((h, w, 3), level(i % 60), np.uint8)
            img[h // 2:] = level(i // 60)
            f = av.VideoFrame.from_ndarray(img, format="rgb24")
            f.pts = int(round(t / time_base))
            f.time_base = time_base
            for p in s.encode(f):
                c.mux(p)
        for p in s.encode():
            c.mux(p)
    return path
