"""Notebook 03: one detector per model name on the feature table; shared with notebook 04: save the
detector and its clip scores, the metrics per evaluation set, MLflow."""
from __future__ import annotations

import time
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import pandas as pd

from .. import modalities, paths, tracking
from ..ingest.sensors import dynamics_groups, group_blocks
from .data import SCORED, SPLITS, calibration_groups, split_of, validation_parts
from .extract import feature_table

SCORE_COLUMNS = ["clip_id", "episode", "participant", "anomaly_type", "clip", "start_s", "end_s", "onset_s", "anomaly",
                 "action"]
LOGGED = ("auroc", "auroc_matched", "auroc_clip_time", "aupr", "prevalence", "f1_paper", "f1_flag_all", "f1_deploy",
          "delay_s", "false_alarms_per_min")


@dataclass
class DetectorResult:
    model: str
    threshold: float          # the detector's own (learnt at fit time from the normal calibration clips)
    fit_s: float
    metrics: pd.DataFrame     # one row per evaluation set x anomaly kind
    auroc_paper: float
    auroc_full: float
    epochs: int = 0           # training epochs run (the autoencoders)
    score_s_per_clip: float = float("nan")
    figure: object = None     # the pixel baseline's reconstructions


def make_detector(p: dict, model: str, blocks: dict, progress: bool = True):
    """The detector a model name stands for, configured from the parameters (its registered builder,
    `modalities.MODELS`)."""
    return modalities.build(p, model, blocks, progress)


def _threshold(p: dict) -> dict:
    return dict(threshold="percentile", percentile=p["threshold_percentile"], k=p["threshold_k"])


def autoencoder(p: dict, model: str, blocks: dict, progress: bool = True):
    """The paper's feature autoencoder: one-modality models use ae_single_*, multimodal ones ae_multi_*, as
    the authors."""
    from ..detectors import FeatureAEDetector
    if len(blocks) == 1:
        arch = dict(bottleneck=p["ae_single_bottleneck"], enc_layers=p["ae_single_layers"],
                    dec_layers=p["ae_single_layers"], lr=p["ae_single_lr"])
    else:
        arch = dict(bottleneck=p["ae_multi_bottleneck"], enc_layers=p["ae_multi_enc_layers"],
                    dec_layers=p["ae_multi_dec_layers"], lr=p["ae_multi_lr"])
    return FeatureAEDetector(**arch, dropout=p["ae_dropout"], weight_decay=p["ae_weight_decay"], epochs=p["ae_epochs"],
                             batch_size=p["ae_batch_size"], patience=p["ae_patience"], seed=p["seed"], blocks=blocks,
                             progress=progress, **_threshold(p))


def fused(p: dict, model: str, blocks: dict, progress: bool = True):
    """A fused model: one scorer a block (`modalities.MODELS[model].scorer`; an autoencoder a block is built as
    the one-modality models'), each block's calibrated p-value, combined."""
    from ..detectors import FusedDetector
    return FusedDetector(blocks, p["fused_combine"], p["fused_calibration_share"], modalities.SCORERS[model],
                         p["fused_neighbours"], p["fused_components"], p["fused_spread_floor"], bottleneck=p["ae_single_bottleneck"],
                         layers=p["ae_single_layers"], dropout=p["ae_dropout"], lr=p["ae_single_lr"],
                         weight_decay=p["ae_weight_decay"], epochs=p["ae_epochs"], batch_size=p["ae_batch_size"],
                         patience=p["ae_patience"], seed=p["seed"], progress=progress, **_threshold(p),
                         motion_points=p["motion_points"], views=modalities.MODELS[model].views,
                         calibration_folds=p["fused_calibration_folds"] if modalities.SCORERS[model] != "ae" else 0,
                         window_s=float(p["fused_window_s"]))


def reference(p: dict, model: str, blocks: dict, progress: bool = True):
    """A scikit-learn reference detector (`model`: iforest, ocsvm, pca)."""
    from ..detectors import ReferenceDetector
    return ReferenceDetector(model, seed=p["seed"], **_threshold(p))


def rule(p: dict, model: str, blocks: dict, progress: bool = True):
    """A trivial reference scorer (`model`: clip_time, gripper_rule, torque_rule)."""
    from ..detectors import RuleScorer
    return RuleScorer(model, **_threshold(p))


def sensor_groups(t, p: dict) -> list[int]:
    """Columns per sensor bin of each channel group of `sensor_channels` (read from the table's first bag)."""
    from ..ingest.sensors import read_streams
    from ..ingest.table import read_manifest
    m = read_manifest(t.root)
    bags = [b for b in m.bag if isinstance(b, str) and b]
    if not bags:
        raise ValueError(f"{t.root}: no recording has a bag, so no sensor rule can run")
    widths = [s.values.shape[1] for s in read_streams(Path(t.root) / bags[0], p["sensor_channels"])]
    if sum(widths) * p["sensor_bins"] != t.blocks["sensor"].shape[1]:
        raise ValueError(f"{t.root / bags[0]}: channel widths {widths} x {p['sensor_bins']} bins do not match the "
                         f"sensor block's {t.blocks['sensor'].shape[1]} columns")
    return widths


def rule_inputs(model: str, t, p: dict) -> np.ndarray:
    """The rule scorers' X: [start time], or [phase, finger opening per bin] (the second channel group,
    summed over fingers), or [phase, joint torques per bin] (the first channel group). The phase is the
    clip's action, its place in the task script."""
    start = t.clips.start_s.to_numpy(float)[:, None]
    if model == "clip_time":
        return start
    widths = sensor_groups(t, p)
    if len(widths) < 2:
        raise ValueError(f"{model} needs two sensor channel groups (joint torques, finger positions) in "
                         f"sensor_channels, got {len(widths)}")
    S = t.blocks["sensor"].reshape(len(t), p["sensor_bins"], sum(widths))
    V = S[:, :, widths[0]:widths[0] + widths[1]].sum(2) if model == "gripper_rule" else \
        S[:, :, :widths[0]].reshape(len(t), -1)
    return np.hstack([t.clips.action_idx.to_numpy(float)[:, None], V])


def model_blocks(p: dict, model: str, t) -> dict[str, np.ndarray]:
    """name -> (clips, width) array of each input block of a model, in column order (a fused model's sensor
    block split into its channel groups, `modalities.fused_blocks`)."""
    names = modalities.parse(model)
    missing = [b for b in names if b not in t.blocks]
    if missing:
        why = ("the phase decoded by the run's task grammar (finetune/grammar.json, written by notebook 01)"
               if missing[0] in (modalities.PHASE, modalities.CONTEXT) else "which this dataset lacks")
        raise ValueError(f"model {model!r} needs the {missing[0]!r} block: {why}")
    if model not in modalities.FUSED or not {"sensor", modalities.DYNAMICS} & set(names):
        return {b: t.blocks[b] for b in names}
    groups = split_groups(t.blocks, sensor_groups(t, p), p["sensor_bins"])
    return {b: groups[b] if b in groups else t.blocks[b] for b in modalities.fused_blocks(names, len(p["sensor_channels"]))}


def split_groups(blocks: dict, widths: list[int], bins: int) -> dict[str, np.ndarray]:
    """The fused models' per-channel-group blocks (`sensor.i`, `dynamics.i`) of the `sensor` and `dynamics`
    blocks present in `blocks`."""
    out = {}
    if "sensor" in blocks:
        out.update(zip(map(modalities.sensor_group, range(len(widths))), group_blocks(blocks["sensor"], widths, bins)))
    if modalities.DYNAMICS in blocks:
        out.update(zip(map(modalities.dynamics_group, range(len(widths))), dynamics_groups(blocks[modalities.DYNAMICS], widths)))
    return out


def design(p: dict, model: str, t) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """(X, ok, split, normal_video) of one model on the feature table: its input columns, which clips it can
    score (every column; a fused model: any block with data, since it combines the blocks a clip has), each
    clip's split and whether it belongs to a normal video."""
    blocks = model_blocks(p, model, t)
    if model in modalities.RULES:
        X = rule_inputs(model, t, p)
        if blocks:  # a clip without complete sensors gets no sensor rule score
            X = np.where(np.isfinite(t.blocks["sensor"]).all(1, keepdims=True), X, np.nan)
    else:
        X = np.hstack(list(blocks.values()))
    if model in modalities.FUSED:
        ok = np.column_stack([np.isfinite(v).any(1) if b == modalities.SILENCE else np.isfinite(v).all(1)
                              for b, v in blocks.items() if b not in modalities.UNSCORED]).any(1)
    else:
        ok = np.isfinite(X).all(1)
    return X, ok, split_of(t.clips, p), (t.clips.anomaly_type == "").to_numpy()


def fit_without(p: dict, model: str, t, participant: str):
    """The model's detector fitted exactly as `run` fits it, but without one training participant's clips:
    what the bundle's cross-calibration scores that participant with."""
    X, ok, split, normal_video = design(p, model, t)
    tr = ok & (split == "train") & normal_video & (t.clips.participant.astype(str) != participant).to_numpy()
    stop, cal = validation_parts(t.clips, p)
    if not tr.any():
        raise ValueError(f"{model}: no normal training clip is left without participant {participant}")
    widths = {b: v.shape[1] for b, v in model_blocks(p, model, t).items()}
    return make_detector(p, model, widths, False).fit(
        X[tr], X_val=X[ok & stop], X_cal=X[ok & cal], groups=calibration_groups(t.clips, p, model, tr))


def run(p: dict, model: str, progress: bool = True, table=None) -> DetectorResult:
    """Fit one feature detector on normal clips of normal training videos (its threshold on the normal
    validation videos); score val and test clips. `table`: the feature table, when the caller has it."""
    t = table if table is not None else feature_table(p)
    names = modalities.parse(model)
    X, ok, split, normal_video = design(p, model, t)
    excluded = {s: int(((split == s) & ~ok).sum()) for s in SPLITS}
    unlabelled = int((split == "unlabelled").sum())
    if sum(excluded.values()) and progress:
        print(f"left out (incomplete {'+'.join(names)}): {excluded}")
    tr = ok & (split == "train") & normal_video
    stop, cal = validation_parts(t.clips, p)
    stop, cal = stop & ok, cal & ok
    det = make_detector(p, model, {b: v.shape[1] for b, v in model_blocks(p, model, t).items()}, progress)
    tracking.log_params({"model": model, "input_dim": X.shape[1], "train_clips": int(tr.sum()),
                         "val_clips": int(stop.sum()), "calibration_clips": int(cal.sum()),
                         "unlabelled_clips": unlabelled, **{f"excluded_{s}": v for s, v in excluded.items()},
                         **det.describe()})
    t0 = time.perf_counter()
    det.fit(X[tr], X_val=X[stop], X_cal=X[cal], groups=calibration_groups(t.clips, p, model, tr),
            cal_streams=(t.clips.episode.to_numpy()[cal], t.clips.end_s.to_numpy(float)[cal]))
    fit_s = time.perf_counter() - t0
    keep = ok & np.isin(split, SCORED)
    log_history(det.history_)
    extra = {f"err_{k}": v for k, v in det.block_errors(X[keep]).items()}
    clips = t.clips[keep]
    scores = det.stream_scores(X[keep], clips.episode.to_numpy(), clips.end_s.to_numpy(float))
    return finish(p, model, det, clips, scores, split[keep], fit_s, extra)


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
