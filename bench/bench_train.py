"""Training speed: a fine-tuning epoch of the CPU-default backbone and a pixel-autoencoder epoch (the CPU
default and the paper's clip size), each in the default memory layout ("before") and in channels-last
("after", what the suite runs), measured in one run through the suite's own `finetune.fit` and
`PixelAEDetector.fit` on synthetic clips, the two layouts alternating. Also the final training loss of
each, to show the arithmetic is the same. `python bench/bench_train.py [--clips 96] [--repeats 2]`;
writes results/bench/train.csv."""
from __future__ import annotations

import argparse
import tempfile
import time
from pathlib import Path

import numpy as np
import torch
from common import machine, write_table

from madri_core import detectors, finetune as ft, params as P

LAYOUTS = {"before (contiguous)": torch.contiguous_format, "after (channels_last)": torch.channels_last_3d}


def finetune_epoch(p: dict, clips: int, epochs: int) -> tuple[float, float]:
    """(seconds per epoch after the first, the last epoch's training loss) of `finetune.fit` on random clips."""
    g = torch.Generator().manual_seed(0)
    side = p["crop"] + 2 * p["ft_crop_jitter"]
    X = (torch.rand(clips, 3, p["frames_kept"], side, side, generator=g) * 4 - 2).half()
    V = X[: clips // 4]  # validation clips too carry the jitter margin (fit crops their centre)
    y = torch.randint(0, 7, (clips,), generator=g).numpy()
    stamps = []
    with tempfile.TemporaryDirectory() as d:
        out = ft.fit({**p, "ft_epochs": epochs, "ft_patience": epochs + 1}, X, y, V, y[: clips // 4],
                     Path(d), on_epoch=lambda ep, m: stamps.append(time.perf_counter()), progress=False)
    return float(np.median(np.diff(stamps))), out["state"]["history"][-1]["train_loss"]


def pixel_epoch(p: dict, clips: int, epochs: int) -> tuple[float, float]:
    g = torch.Generator().manual_seed(0)
    shape = (clips, 1, p["pixel_frames"], p["pixel_size"], p["pixel_size"])
    X = torch.randint(0, 256, shape, generator=g, dtype=torch.uint8)
    det = detectors.PixelAEDetector(p["pixel_channels"], p["pixel_lr"], epochs, p["pixel_batch_size"], epochs + 1,
                                    progress=False)
    t0 = time.perf_counter()
    det.fit(X, X_val=X[: max(2, clips // 4)])
    return (time.perf_counter() - t0) / epochs, det.history_["train_loss"][-1]


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__)
    ap.add_argument("--clips", type=int, default=96, help="training clips per epoch (CPU default)")
    ap.add_argument("--repeats", type=int, default=2, help="runs per layout, alternating; the median is kept")
    args = ap.parse_args(argv)
    default, base = P.load("params/default.yaml"), P.load("params/base.yaml")
    cases = [("fine-tuning", "default", lambda: finetune_epoch(default, args.clips, 3), args.clips),
             ("pixel autoencoder", "default", lambda: pixel_epoch(default, args.clips, 2), args.clips),
             ("pixel autoencoder", "paper size", lambda: pixel_epoch(base, 8, 1), 8)]
    rows = []
    for what, cfg, run, clips in cases:
        got = {name: [] for name in LAYOUTS}
        for _ in range(args.repeats):
            for name, fmt in LAYOUTS.items():
                ft.CHANNELS_LAST = detectors.CHANNELS_LAST = fmt  # the layout the suite's training uses
                got[name].append(run())
        ft.CHANNELS_LAST = detectors.CHANNELS_LAST = torch.channels_last_3d
        before = np.median([s for s, _ in got["before (contiguous)"]])
        for name, runs in got.items():
            s = float(np.median([s for s, _ in runs]))
            rows.append({"training": what, "config": cfg, "layout": name, "clips": clips, "s_per_epoch": s,
                         "s_per_clip": s / clips, "speedup": before / s, "train_loss": runs[-1][1]})
    write_table("train", [{**r, **machine()} for r in rows])


if __name__ == "__main__":
    main()
