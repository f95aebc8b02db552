"""Notebook 04: the full-video baseline — grayscale pixel clips, a 3D-conv autoencoder, the same scoring."""
from __future__ import annotations

import time

import numpy as np

from .. import tracking
from ..ingest.preprocess import Preprocess
from ..modalities import PIXEL
from .data import SCORED, SPLITS, UNLABELLED, clip_table, split_of, validation_parts
from .detect import DetectorResult, finish, log_history


def build(p: dict, model: str = PIXEL, blocks: dict | None = None, progress: bool = True):
    """The pixel baseline's 3D-conv autoencoder, configured from the parameters."""
    from ..detectors import PixelAEDetector
    return PixelAEDetector(p["pixel_channels"], p["pixel_lr"], p["pixel_epochs"], p["pixel_batch_size"],
                           p["ae_patience"], p["seed"], progress=progress, threshold="percentile",
                           percentile=p["threshold_percentile"], k=p["threshold_k"])


def run(p: dict, progress: bool = True) -> DetectorResult:
    import torch

    from .. import report
    from ..finetune import clip_tensors
    t = clip_table(p, progress)
    pre = Preprocess(p["pixel_size"], p["pixel_size"], p["pixel_frames"], grayscale=True, normalize=False)
    split = split_of(t.clips, p)
    normal_video = (t.clips.anomaly_type == "").to_numpy()
    use = np.isin(split, SPLITS + (UNLABELLED,))
    X = clip_tensors(t.subset(use), pre, progress, "decode pixel clips", dtype=torch.uint8)
    split, normal_video, clips = split[use], normal_video[use], t.clips[use].reset_index(drop=True)
    tr = (split == "train") & normal_video
    stop, cal = validation_parts(clips, p)
    det = build(p, PIXEL, {}, progress)
    tracking.log_params({"model": PIXEL, "input": f"1x{p['pixel_frames']}x{p['pixel_size']}x{p['pixel_size']}",
                         "train_clips": int(tr.sum()), "val_clips": int(stop.sum()), "calibration_clips": int(cal.sum()),
                         **det.describe()})
    t0 = time.perf_counter()
    det.fit(X[torch.from_numpy(tr)], X_val=X[torch.from_numpy(stop)], X_cal=X[torch.from_numpy(cal)])
    fit_s = time.perf_counter() - t0
    log_history(det.history_)
    keep = np.isin(split, SCORED)
    t1 = time.perf_counter()
    scores = det.decision_function(X[torch.from_numpy(keep)])
    score_s = (time.perf_counter() - t1) / max(int(keep.sum()), 1)
    test_anom = np.flatnonzero((split == "test") & clips.anomaly.to_numpy())
    show = X[[int(test_anom[0]) if len(test_anom) else 0]]
    fig = report.pixel_grid(show.float().numpy() / 255, det.reconstruct(show))
    tracking.log_figure(fig, "reconstruction_grid.png")
    tracking.log_metrics({"score_s_per_clip": score_s, "epochs_run": len(det.history_["train_loss"])})
    res = finish(p, PIXEL, det, clips[keep], scores, split[keep], fit_s)
    res.figure, res.score_s_per_clip = fig, score_s
    return res
