"""Notebook 03: one detector per model name on the feature table; shared with notebook 04: save the
detector and its clip scores, the metrics per evaluation set, MLflow."""
from __future__ import annotations

import time
from dataclasses import dataclass

import numpy as np
import pandas as pd

from .. import modalities, paths, tracking
from .data import SPLITS, split_of
from .extract import feature_table

SCORE_COLUMNS = ["clip_id", "episode", "participant", "anomaly_type", "clip", "start_s", "end_s", "onset_s", "anomaly",
                 "action"]
LOGGED = ("auroc", "auroc_matched", "auroc_clip_time", "aupr", "prevalence", "f1_paper", "f1_flag_all", "f1_deploy",
          "delay_s", "false_alarms_per_min")


@dataclass
class DetectorResult:
    model: str
    threshold: float          # the detector's own (learnt at fit time from normal validation clips)
    fit_s: float
    metrics: pd.DataFrame     # one row per evaluation set x anomaly kind
    auroc_paper: float
    auroc_full: float
    epochs: int = 0           # training epochs run (the autoencoders)
    score_s_per_clip: float = float("nan")
    figure: object = None     # the pixel baseline's reconstructions


def make_detector(p: dict, model: str, blocks: dict, progress: bool = True):
    """The detector a model name stands for, configured from the parameters (one-modality autoencoders
    use ae_single_*, multimodal ones ae_multi_*, as the authors)."""
    from ..detectors import FeatureAEDetector, ReferenceDetector
    thr = dict(threshold="percentile", percentile=p["threshold_percentile"], k=p["threshold_k"])
    if model in modalities.REFERENCE:
        return ReferenceDetector(model, seed=p["seed"], **thr)
    if len(blocks) == 1:
        arch = dict(bottleneck=p["ae_single_bottleneck"], enc_layers=p["ae_single_layers"],
                    dec_layers=p["ae_single_layers"], lr=p["ae_single_lr"])
    else:
        arch = dict(bottleneck=p["ae_multi_bottleneck"], enc_layers=p["ae_multi_enc_layers"],
                    dec_layers=p["ae_multi_dec_layers"], lr=p["ae_multi_lr"])
    return FeatureAEDetector(**arch, dropout=p["ae_dropout"], weight_decay=p["ae_weight_decay"], epochs=p["ae_epochs"],
                             batch_size=p["ae_batch_size"], patience=p["ae_patience"], seed=p["seed"], blocks=blocks,
                             progress=progress, **thr)


def run(p: dict, model: str, progress: bool = True) -> DetectorResult:
    """Fit one feature detector on normal clips of normal training videos (its threshold on the normal
    validation videos); score val and test clips."""
    t = feature_table(p)
    names = modalities.parse(model)
    missing = [b for b in names if b not in t.blocks]
    if missing:
        raise ValueError(f"model {model!r} needs the {missing[0]!r} block, which this dataset lacks")
    X = np.hstack([t.blocks[b] for b in names])
    ok = np.isfinite(X).all(1)
    split = split_of(t.clips, p)
    normal_video = (t.clips.anomaly_type == "").to_numpy()
    excluded = {s: int(((split == s) & ~ok).sum()) for s in SPLITS}
    if sum(excluded.values()):
        print(f"left out (incomplete {'+'.join(names)}): {excluded}")
    tr = ok & (split == "train") & normal_video
    va = ok & (split == "val") & normal_video
    det = make_detector(p, model, {b: t.blocks[b].shape[1] for b in names}, progress)
    tracking.log_params({"model": model, "input_dim": X.shape[1], "train_clips": int(tr.sum()), "val_clips": int(va.sum()),
                         **{f"excluded_{s}": v for s, v in excluded.items()}, **det.describe()})
    t0 = time.perf_counter()
    det.fit(X[tr], X_val=X[va])
    fit_s = time.perf_counter() - t0
    keep = ok & np.isin(split, ("val", "test"))
    log_history(det.history_)
    extra = {f"err_{k}": v for k, v in det.block_errors(X[keep]).items()}
    return finish(p, model, det, t.clips[keep], det.decision_function(X[keep]), split[keep], fit_s, extra)


def log_history(history: dict) -> None:
    for k, h in enumerate(history["val_loss"]):
        tracking.log_metrics({"train_loss": history["train_loss"][k], "val_loss": h}, step=k + 1)


def finish(p: dict, model: str, det, clips: pd.DataFrame, scores: np.ndarray, split: np.ndarray,
           fit_s: float, extra: dict | None = None) -> DetectorResult:
    """Save the detector and its clip scores (alarms by its threshold); metrics per evaluation set; MLflow."""
    from .. import report
    from ..scoring import fit_threshold
    det.save(paths.detector_file(p["name"], model))
    df = clips[SCORE_COLUMNS].copy()
    df["split"], df["score"] = split, scores
    for k, v in (extra or {}).items():
        df[k] = v
    thr = det.threshold_
    thr_k = fit_threshold(det.val_scores_, "mean_std", k=p["threshold_k"])  # the second deployable rule, reported
    df["alarm"] = df.score > thr
    with paths.atomic_write(paths.scores_file(p["name"], model)) as tmp:
        df.to_parquet(tmp, index=False)
    metrics = report.model_metrics(p, model, df, thr, thr_k)
    with paths.atomic_write(paths.model_metrics(p["name"], model)) as tmp:
        metrics.to_csv(tmp, index=False)
    main = metrics[metrics.kind == "all"].set_index("eval_set")
    for es, row in main.iterrows():
        tracking.log_metrics({f"{es}/{k}": float(row[k]) for k in LOGGED if np.isfinite(row[k])})
    tracking.log_metrics({"threshold_percentile": thr, "threshold_mean_std": thr_k, "fit_s": fit_s})
    tracking.log_artifact(paths.scores_file(p["name"], model))
    return DetectorResult(model=model, threshold=thr, fit_s=fit_s, metrics=metrics,
                          auroc_paper=float(main.loc["paper", "auroc"]), auroc_full=float(main.loc["full", "auroc"]),
                          epochs=len(det.history_["train_loss"]))
