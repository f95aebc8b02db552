"""Layered, flat, validated parameter sets: params/base.yaml, then a small difference file.

A difference file names its parent with `extends:` (beside the file, else in params/; without it, params/base.yaml). Every key must exist in
base.yaml and keep its type (an int may stand for a float); anything else is an error naming the
file, raised before any work starts."""
from __future__ import annotations

import functools
import re
from pathlib import Path

import yaml

from . import paths

BASE = "base.yaml"


class ParamsError(ValueError):
    pass


# One home for each key of base.yaml, by what consumes it (tests/test_params.py: every key sits in exactly one
# section). A stage's run identity is its sections' values (`identity`), so a key that cannot reach a stage cannot
# invalidate its outputs, and no key has to be listed as exempt.
SECTIONS = {
    "run": ("name", "models", "sweep_workers", "cluster_jobs", "cluster_cores", "cluster_memory", "cluster_walltime",
            "cluster_queue"),  # what to run and how wide (on one machine, on a Slurm cluster): no output depends on them
    "data": ("data_dir", "fps", "clip_frames", "clip_stride", "partial_clip", "anomaly_fraction", "resize", "crop",
             "frames_kept", "sensor_channels", "sensor_bins", "sensor_max_gap_s", "scene_graph_format"),
    "motion": ("motion_inputs", "motion_points"),  # the effort and motion blocks (phase_ext's): no fine-tuning reads them
    "seed": ("seed",),
    "participants": ("train_participants", "val_participants"),  # who the stages learn from
    "test": ("test_participants",),  # who they are scored on
    "backbone": ("backbone", "weights", "embed_dim", "depths", "num_heads", "window_size", "patch_size", "time_bins",
                 "pos_embed", "stem"),
    "finetune": ("ft_epochs", "ft_batch_size", "ft_lr", "ft_weight_decay", "ft_schedule", "ft_patience",
                 "ft_class_weights", "ft_train_stride", "ft_crop_jitter", "ft_color_jitter", "ft_time_reversal",
                 "ft_label", "ft_episodes", "ft_warmup_epochs", "ft_drop_path"),
    "ft_from": ("ft_from",),  # another run's backbone instead of fine-tuning
    "extract": ("extract_batch", "extract_mode"),
    "grammar": ("grammar_smoothing",),
    "detect": ("ae_single_layers", "ae_single_bottleneck", "ae_single_lr", "ae_multi_enc_layers", "ae_multi_dec_layers",
               "ae_multi_bottleneck", "ae_multi_lr", "ae_dropout", "ae_weight_decay", "ae_epochs", "ae_batch_size",
               "ae_patience", "fused_combine", "fused_calibration_share", "fused_calibration_folds",
               "fused_calibration_unit", "fused_window_s",
               "fused_neighbours", "fused_spread_floor", "fused_components", "n_thresholds", "threshold_percentile",
               "threshold_k", "bootstrap"),
    "pixel": ("pixel_frames", "pixel_size", "pixel_channels", "pixel_epochs", "pixel_batch_size", "pixel_lr"),
    "study": ("study_folds", "study_backbone_seeds", "study_backbone_folds", "study_detector_seeds", "study_pixel_seeds",
              "study_bootstrap", "study_share"),
}
# the sections each stage's outputs depend on: the fine-tuned weights (its resume identity), and a detector run's
# outputs (what lets the study reuse the single split's run)
STAGES = {"finetune": ("data", "seed", "participants", "backbone", "finetune"),
          "detect": tuple(k for k in SECTIONS if k not in ("run", "study"))}


def section_of(key: str) -> str:
    for name, keys in SECTIONS.items():
        if key in keys:
            return name
    raise KeyError(f"{key!r} is in no section of params.SECTIONS")


@functools.lru_cache(maxsize=None)
def _section_classes(base_file: str, mtime_ns: int) -> dict:
    """section name -> its frozen dataclass, typed as base.yaml's defaults (built once per version of the file)."""
    import dataclasses
    base = _read(Path(base_file))
    return {name: dataclasses.make_dataclass(name.title().replace("_", ""), [(k, type(base[k])) for k in keys],
                                             frozen=True) for name, keys in SECTIONS.items()}


def sections(params: dict) -> dict:
    """section name -> a frozen dataclass of its values, typed as base.yaml's defaults (a read-only, typed view)."""
    base_file = (paths.PARAMS / BASE).resolve()
    classes = _section_classes(str(base_file), base_file.stat().st_mtime_ns)
    return {name: cls(**{k: params[k] for k in SECTIONS[name]}) for name, cls in classes.items()}


def identity(params: dict, stage: str) -> dict:
    """The values of the sections `stage` consumes (`STAGES`), the dataset by its resolved folder (a relative path,
    an absolute one and a link to it are the same dataset) and by what is in it (`provenance.dataset_identity`): a dataset
    regenerated in place by another simulator is another dataset."""
    import dataclasses
    typed = sections(params)
    q = {k: v for sec in STAGES[stage] for k, v in dataclasses.asdict(typed[sec]).items()}
    if "data_dir" in q:
        d = Path(q["data_dir"])
        q["data_dir"] = str((d if d.is_absolute() else paths.ROOT / d).resolve())
        from .provenance import dataset_identity
        q["dataset"] = dataset_identity(Path(q["data_dir"]))
    return q


def read_mapping(path: Path, what: str = "parameter file", error=ValueError) -> dict:
    """A YAML file holding one mapping (safe loader: no tags that build objects), or `error` naming the file."""
    path = Path(path)
    try:
        doc = yaml.safe_load(path.read_text())
    except OSError as e:
        raise error(f"{path}: cannot read the {what} ({e.strerror or e})") from e
    except yaml.YAMLError as e:
        raise error(f"{path}: not valid YAML ({e})") from e
    if doc is None:
        return {}
    if not isinstance(doc, dict):
        raise error(f"{path}: a {what} is a flat mapping of keys to values, got {type(doc).__name__}")
    return doc


def _read(path: Path) -> dict:
    return read_mapping(path, "parameter file", ParamsError)


def _check(key, value, default, path: Path):
    if isinstance(default, bool) or isinstance(value, bool):
        ok = isinstance(value, bool) and isinstance(default, bool)
    elif isinstance(default, float):
        ok = isinstance(value, (int, float))
        value = float(value) if ok else value
    elif isinstance(default, list):
        ok = isinstance(value, list)
    else:
        ok = isinstance(value, type(default))
    if isinstance(value, dict):
        ok = False
    if not ok:
        raise ParamsError(f"{path}: {key} must be {type(default).__name__} like {default!r}, got {value!r}")
    return value


def load(path: str | Path) -> dict:
    """The parameters of `path` layered over its parents; adds `name` (the file's stem) unless set."""
    path = Path(path)
    if not path.is_absolute() and not path.exists():
        path = paths.PARAMS / path
    path = path.resolve()
    base_path = (paths.PARAMS / BASE).resolve()
    base = _read(base_path)
    chain, p, seen = [], path, set()
    while p != base_path:
        if p in seen:
            raise ParamsError(f"{p}: `extends` forms a cycle")
        seen.add(p)
        doc = _read(p)
        chain.append((p, doc))
        parent = doc.get("extends")
        if parent is None:
            p = base_path
            continue
        here, there = (p.parent / parent).resolve(), (paths.PARAMS / parent).resolve()
        p = here if here.exists() else there
        if not p.exists():
            raise ParamsError(f"{chain[-1][0]}: extends {parent!r}, which does not exist")
    params = dict(base)
    for p, doc in reversed(chain):
        for k, v in doc.items():
            if k == "extends":
                continue
            if k not in base:
                raise ParamsError(f"{p}: unknown parameter {k!r} (known: see {base_path.name})")
            params[k] = _check(k, v, base[k], p)
    if not params.get("name"):
        params["name"] = path.stem
    validate(params, path)
    return params


def validate(params: dict, path: Path | str = "<params>") -> None:
    """Value checks that types alone do not catch, section by section."""
    def need(cond, msg):
        if not cond:
            raise ParamsError(f"{path}: {msg}")
    for check in (_check_clips, _check_finetune, _check_backbone, _check_cluster, _check_detectors):
        check(params, need)


def _check_clips(params: dict, need) -> None:
    """Clips, sensors and the participant split."""
    need(params["partial_clip"] in ("drop", "pad"), f"partial_clip must be drop or pad, got {params['partial_clip']!r}")
    need(params["clip_frames"] >= 2 and params["clip_stride"] >= 1, "clip_frames >= 2 and clip_stride >= 1")
    need(1 <= params["frames_kept"] <= params["clip_frames"], "frames_kept must lie in [1, clip_frames]")
    need(params["crop"] <= params["resize"], "crop must not exceed resize")
    need(params["sensor_bins"] >= 1, "sensor_bins must be >= 1")
    need(isinstance(params["motion_points"], int) and params["motion_points"] >= 3, "motion_points must be an integer >= 3")
    need(0.0 <= params["anomaly_fraction"] < 1.0, "anomaly_fraction must lie in [0, 1)")
    splits = [set(params[k]) for k in ("train_participants", "val_participants", "test_participants")]
    need(all(splits), "train, val and test participants must each be non-empty")
    need(not (splits[0] & splits[1] or splits[0] & splits[2] or splits[1] & splits[2]),
         "a participant sits in more than one split")


def _check_finetune(params: dict, need) -> None:
    """The fine-tuning stage."""
    need(params["ft_schedule"] in ("plateau", "cosine"), f"ft_schedule must be plateau or cosine, got {params['ft_schedule']!r}")
    need(params["ft_label"] in ("majority", "fraction"), f"ft_label must be majority or fraction, got {params['ft_label']!r}")
    need(params["ft_episodes"] in ("all", "normal"), f"ft_episodes must be all or normal, got {params['ft_episodes']!r}")
    need(0 <= params["ft_warmup_epochs"] < max(params["ft_epochs"], 1), "ft_warmup_epochs must lie in [0, ft_epochs)")
    need(params["grammar_smoothing"] > 0, "grammar_smoothing must be > 0 (a failure may break the task's script)")
    src = params["ft_from"]
    need(not src or (re.fullmatch(r"[A-Za-z0-9][A-Za-z0-9_.-]*", src) is not None and src != params.get("name")),
         f"ft_from must name another run (a folder of results/), got {src!r}")
    need(0.0 <= params["ft_drop_path"] < 1.0, "ft_drop_path must lie in [0, 1)")
    pairs = params["ft_time_reversal"]
    need(all(isinstance(q, list) and len(q) == 2 for q in pairs), "ft_time_reversal is a list of [action, action] pairs")
    from .vocab import ACTIONS
    named = [a for q in pairs for a in q]
    need(all(a in ACTIONS for a in named), f"ft_time_reversal names an unknown action (known: {', '.join(ACTIONS)})")
    need(len(set(named)) == len(named), "ft_time_reversal names an action twice")


def _check_backbone(params: dict, need) -> None:
    """The backbone and how features are extracted: the enumerations from the modules that own them."""
    from .choices import ARCHS, CUSTOM, MODES, STEMS  # one home each, shared with features and models/swin
    modes = ("auto",) + MODES
    need(params["extract_mode"] in modes, f"extract_mode must be one of {', '.join(modes)}, got {params['extract_mode']!r}")
    archs = (*ARCHS, CUSTOM)
    need(params["backbone"] in archs, f"backbone must be one of {', '.join(archs)}, got {params['backbone']!r}")
    need(isinstance(params["time_bins"], int) and params["time_bins"] >= 1, "time_bins must be an integer >= 1")
    need(params["stem"] in STEMS, f"stem must be one of {', '.join(STEMS)}, got {params['stem']!r}")
    need(params["stem"] == "patch" or params["backbone"] == CUSTOM,
         f"stem {params['stem']!r} is for the custom backbone only (swin3d_t/s/b keep torchvision's patch embedding, "
         "which their Kinetics weights fit)")
    need(not params["pos_embed"] or params["stem"] in ("conv", "motion"), "pos_embed needs stem conv or motion")


def _check_cluster(params: dict, need) -> None:
    """The sweep's workers and the Slurm cluster."""
    need(isinstance(params["sweep_workers"], int) and params["sweep_workers"] >= 1, "sweep_workers must be an integer >= 1")
    for k in ("cluster_jobs", "cluster_cores"):
        need(isinstance(params[k], int) and params[k] >= 1, f"{k} must be an integer >= 1, got {params[k]!r}")
    need(re.fullmatch(r"\d+(\.\d+)?\s*[KMGT]i?B", str(params["cluster_memory"])) is not None,
         f"cluster_memory must be an amount such as 16GB, got {params['cluster_memory']!r}")
    need(re.fullmatch(r"(\d+-)?\d{1,3}:\d{2}:\d{2}", str(params["cluster_walltime"])) is not None,
         f"cluster_walltime must be [D-]HH:MM:SS, got {params['cluster_walltime']!r}")


def _check_detectors(params: dict, need) -> None:
    """The fused detectors and the models of the sweep."""
    from .modalities import CALIBRATION_UNITS, COMBINERS
    need(params["fused_combine"] in COMBINERS, f"fused_combine must be one of {', '.join(COMBINERS)}, got "
         f"{params['fused_combine']!r}")
    need(0.0 < params["fused_calibration_share"] < 1.0, "fused_calibration_share must lie in (0, 1)")
    folds = params["fused_calibration_folds"]
    need(isinstance(folds, int) and not isinstance(folds, bool) and (folds == 0 or folds >= 2),
         f"fused_calibration_folds must be 0 (the held-out share) or an integer >= 2, got {folds!r}")
    need(params["fused_calibration_unit"] in CALIBRATION_UNITS, "fused_calibration_unit must be one of "
         f"{', '.join(CALIBRATION_UNITS)}, got {params['fused_calibration_unit']!r}")
    need(isinstance(params["fused_window_s"], (int, float)) and not isinstance(params["fused_window_s"], bool)
         and 0 <= params["fused_window_s"] < float("inf"), "fused_window_s must be a number of seconds >= 0, got "
         f"{params['fused_window_s']!r}")
    need(isinstance(params["fused_neighbours"], int) and params["fused_neighbours"] >= 1, "fused_neighbours must be "
         f"an integer >= 1, got {params['fused_neighbours']!r}")
    need(isinstance(params["fused_spread_floor"], (int, float)) and 0 <= params["fused_spread_floor"] <= 1,
         f"fused_spread_floor must be a number in [0, 1], got {params['fused_spread_floor']!r}")
    need(isinstance(params["fused_components"], int) and params["fused_components"] >= 1, "fused_components must be "
         f"an integer >= 1, got {params['fused_components']!r}")
    from .modalities import MODELS
    for m in params["models"]:
        need(m in MODELS, f"unknown model {m!r} in models (known: {', '.join(MODELS)})")


def with_overrides(params: dict, overrides: dict, source: str = "overrides") -> dict:
    """`params` with some keys replaced (a notebook's `overrides` parameter), type-checked like a file."""
    base = _read((paths.PARAMS / BASE).resolve())
    out = dict(params)
    for k, v in (overrides or {}).items():
        if k not in base:
            raise ParamsError(f"{source}: unknown parameter {k!r} (known: see {BASE})")
        out[k] = _check(k, v, base[k], Path(source))
    validate(out, source)
    return out
