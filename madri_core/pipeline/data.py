"""The run's dataset as the stages see it: the clip table (broken inputs stop the run) and the split."""
from __future__ import annotations

from pathlib import Path

import numpy as np
import pandas as pd

from .. import paths, tracking
from ..ingest import table as tables

SPLITS = ("train", "val", "test")
UNLABELLED = "unlabelled"  # clips of recordings without labels: extracted and scored, never fitted on nor in metrics
SCORED = ("val", "test", UNLABELLED)


def data_root(p: dict) -> Path:
    d = Path(p["data_dir"])
    return d if d.is_absolute() else (paths.ROOT / d).resolve()


def clip_table(p: dict, progress: bool = True, **override) -> tables.ClipTable:
    """The clip table of the run's dataset; broken inputs stop the run with every error listed."""
    q = {**p, **override}
    t = tables.load(data_root(q), q, progress=progress)
    errs = t.errors()
    if len(errs):
        raise ValueError(f"{len(errs)} broken input(s) in {data_root(q)} (run `python -m madri_core prepare "
                         "--data ...` for the full report):\n" + "\n".join(errs.reason.head(10)))
    return t


def split_of(clips: pd.DataFrame, p: dict) -> np.ndarray:
    """'train', 'val', 'test' or '' per clip, by participant; 'unlabelled' for a recording without labels,
    whoever recorded it."""
    s = np.full(len(clips), "", dtype=object)
    for name in SPLITS:
        s[clips.participant.isin(p[f"{name}_participants"]).to_numpy()] = name
    if "labelled" in clips:
        s[~clips.labelled.to_numpy(bool)] = UNLABELLED
    return s


def calibration_groups(clips: pd.DataFrame, p: dict, model: str, rows: np.ndarray) -> np.ndarray:
    """The unit each of the training clips `rows` is held out by in `model`'s fit (its `groups`): the clip's
    recording; for a phase scorer's cross-fitted block calibration with `fused_calibration_unit` participant,
    its participant (each person's clips calibrated by blocks fitted without that person), where the rows hold
    at least `fused_calibration_folds` people (one person, as cross-calibration leaves: recordings)."""
    from .. import modalities
    c = clips[rows]
    by_person = (p["fused_calibration_unit"] == "participant" and p["fused_calibration_folds"] >= 2
                 and modalities.SCORERS.get(model) in ("knn", "gauss")
                 and c.participant.nunique() >= p["fused_calibration_folds"])
    return (c.participant if by_person else c.episode).astype(str).to_numpy()


def validation_parts(clips: pd.DataFrame, p: dict) -> tuple[np.ndarray, np.ndarray]:
    """(early stopping, calibration): two disjoint masks over `clips` from the normal recordings of the
    validation participants: an autoencoder picks its epoch on the first, and thresholds, p-values and alarm
    rules are fitted on the second, never on the scores that chose the epoch. With at least 4 such recordings
    they split by recording (seeded; calibration gets half, rounded up); with 1 to 3 each recording splits in
    time: the clips ending by its midpoint stop early, those starting from it calibrate (a clip across the
    midpoint is in neither), so the parts stay disjoint in time at any clip stride."""
    val = (split_of(clips, p) == "val") & (clips.anomaly_type.fillna("") == "").to_numpy()
    episodes = np.array(sorted(set(clips.episode[val].astype(str))), dtype=object)
    if not len(episodes):
        raise ValueError(f"the validation participants {p['val_participants']} have no normal recording: early "
                         "stopping and calibration need at least one")
    if len(episodes) >= 4:
        order = np.random.default_rng(p["seed"]).permutation(len(episodes))
        in_cal = clips.episode.astype(str).isin(set(episodes[order[:(len(episodes) + 1) // 2]])).to_numpy()
        return val & ~in_cal, val & in_cal
    start, end = clips.start_s.to_numpy(float), clips.end_s.to_numpy(float)
    mid = (clips.groupby("episode").end_s.transform("max") / 2.0).to_numpy(float)
    return val & (end <= mid + 1e-9), val & (start >= mid - 1e-9)


def publish(fig, path: Path) -> Path:
    """A figure into the run's folder (atomically) and into the active MLflow run, under its file name."""
    with paths.atomic_write(path) as tmp:
        fig.savefig(tmp, dpi=110, bbox_inches="tight")
    tracking.log_figure(fig, path.name)
    return path
