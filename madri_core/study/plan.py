"""The study's plan: the participant folds, the backbone and detector seeds of each, the run folders, and which
finished runs a fold may share (the single-split run's fine-tuning and detectors, when their configuration is
the same)."""
from __future__ import annotations

import shutil

from .. import modalities, params, paths
from ..folds import Fold, make_folds


def participants_of(p: dict) -> list[str]:
    from ..ingest.table import read_manifest
    from ..pipeline.data import data_root
    return sorted(read_manifest(data_root(p)).participant.astype(str).unique())


def plan(p: dict) -> list[Fold]:
    """The study's folds: fold 0 is the params' own split, the others follow folds.make_folds' rule."""
    first = {k: p[k] for k in ("train_participants", "val_participants", "test_participants")}
    return make_folds(participants_of(p), p["study_folds"], len(p["val_participants"]), p["seed"], first=first)


def backbone_seeds(p: dict, fold: int) -> list[int]:
    n = p["study_backbone_seeds"] if fold in p["study_backbone_folds"] else 1
    return [p["seed"] + b for b in range(n)]


def detector_seeds(p: dict, model: str, bb: int) -> list[int]:
    if model in modalities.RULES:
        return [p["seed"]] if bb == p["seed"] else []
    if model == modalities.PIXEL:
        return [p["seed"] + d for d in range(min(p["study_pixel_seeds"], p["study_detector_seeds"]))] if bb == p["seed"] else []
    return [p["seed"] + d for d in range(p["study_detector_seeds"])]


def run_name(p: dict, fold: int, bb: int, seed: int | None = None) -> str:
    name = f"{p['name']}/fold{fold}_bb{bb}"
    return name if seed is None else f"{name}/seed{seed}"


def fold_params(p: dict, fold: Fold, bb: int) -> dict:
    return {**p, **fold.params(), "seed": bb, "name": run_name(p, fold.index, bb)}


# ---------------------------------------------------------------- stages
def finetune_done(q: dict) -> bool:
    from .. import finetune
    ck, gram = paths.checkpoint(q["name"]), paths.grammar_file(q["name"])
    return ck.exists() and gram.exists() and finetune.load_checkpoint(ck)["meta"]["config_id"] == finetune.config_id(q)


def share_checkpoint(q: dict, other: str) -> bool:
    """Fold 0, backbone seed 0: take the single-split run's fine-tuning when its configuration is the same."""
    if not other or not finetune_done({**q, "name": other}):
        return False
    with paths.atomic_write(paths.finetune_dir(q["name"])) as tmp:
        shutil.copytree(paths.finetune_dir(other), tmp)
    return True


def detector_identity(q: dict) -> dict:
    """The parameters a detector run's outputs depend on (`params.identity`; the dataset by its resolved folder)."""
    return params.identity(q, "detect")


def same_run(p: dict, q: dict, r: dict) -> bool:
    """Whether the detector run `r` (a detector seed of the fold `q`) is the single-split run `study_share`:
    the same parameters (its params file, on the same dataset) and the very same fine-tuned checkpoint."""
    from ..features import file_sha
    other = p["study_share"]
    ck_o, ck_r = paths.checkpoint(other), paths.checkpoint(q["name"])
    if not other or not ck_o.exists() or not ck_r.exists():
        return False
    try:
        o = params.with_overrides(params.load(f"{other}.yaml"), {"data_dir": r["data_dir"]})
    except (FileNotFoundError, ValueError):
        return False
    return detector_identity(o) == detector_identity(r) and file_sha(ck_o) == file_sha(ck_r)


def copy_shared(p: dict, r: dict, model: str) -> bool:
    """Copy the single-split run's outputs of `model` into the run `r` when it has them, fitted after its
    checkpoint was written (so on its features); the caller has checked `same_run`."""
    other = p["study_share"]
    metrics = paths.model_metrics(other, model)
    if not metrics.exists() or metrics.stat().st_mtime < paths.checkpoint(other).stat().st_mtime:
        return False
    with paths.atomic_write(paths.model_dir(r["name"], model)) as tmp:
        shutil.copytree(paths.model_dir(other, model), tmp)
    return True


def share_detector(p: dict, q: dict, r: dict, model: str) -> bool:
    """Fold 0 (`q`), backbone seed 0, detector seed 0 (`r`): take the single-split run's outputs of `model`
    when it is the same run (`same_run`, `copy_shared`)."""
    return same_run(p, q, r) and copy_shared(p, r, model)
