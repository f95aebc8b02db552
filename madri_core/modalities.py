"""Modalities are names, not branches: one name per feature block, a model is a `+`-joined set."""
from __future__ import annotations

from dataclasses import dataclass
from enum import Enum


class Modality(str, Enum):
    VISION = "vision"  # Swin3D features, head removed
    SENSOR = "sensor"  # joint torques + finger positions, K bins max-pooled
    SCENE_GRAPH = "scene_graph"  # objects x predicates, noisy generator output
    SCENE_GRAPH_CLEAN = "scene_graph_clean"  # the simulator's true relations (simulated data only)


# blocks derived from the recording: the online-decoded script position (`phase`, what the fused models condition
# on, unscored), the seconds spent in it (`context`), each stream's longest gap (`silence`, a watchdog), each
# sensor channel's fast motion at its own rate (`dynamics`: impacts and steps that max-pooled bins hide) and the
# previous clip's vision features beside this clip's (`sequence`: what this clip should look like, given the last),
# and on a fine time grid the joint torques (`effort`) and what the arm did (`motion`: joint positions, velocities,
# finger positions and their rates; unscored, what `effort` is predicted from)
PHASE, CONTEXT, SILENCE, DYNAMICS, SEQUENCE = "phase", "context", "silence", "dynamics", "sequence"
EFFORT, MOTION = "effort", "motion"
BLOCKS = tuple(m.value for m in Modality) + (PHASE, CONTEXT, SILENCE, DYNAMICS, SEQUENCE, EFFORT, MOTION)
UNSCORED = (PHASE, MOTION)  # blocks a fused model conditions on, never scores
# views: blocks a fused model computes from another block's columns, scored like any block but with no columns
# of their own (the table, the monitor and the bundle carry only their source): `scene_mass`, the scene graph's
# relation mass (`ingest.graphs.relation_mass`), one number per clip that falls when the person leaves the view
SCENE_MASS = "scene_mass"
VIEWS = {SCENE_MASS: Modality.SCENE_GRAPH.value}  # view -> the block it is computed from
# blocks whose columns share one unit (a relation's confidence in [0, 1]): the phase scorers compare them as they
# are, not standardised, so a relation that normal clips seldom show (a detector's false positive) cannot
# outweigh many that vanish at once (the person left)
SHARED_UNIT = (Modality.SCENE_GRAPH.value, Modality.SCENE_GRAPH_CLEAN.value)
# `all` is every real-world modality: the noisy graph, as a generator would give it. The fused models see the
# same blocks, each scored on its own and turned into a calibrated p-value, combined (detectors.FusedDetector):
# `fused` by one autoencoder a block, `phase_knn` / `phase_gauss` by the distance to normal clips of the same
# decoded phase (k nearest neighbours / a Gaussian), with the time in phase; every one with the watchdog;
# `phase_seq` as `phase_gauss` with context across clips: this clip's features predicted from the previous
# clip's (`detectors.NextClip`), the prediction's error scored against normal clips of the same phase;
# `phase_ext` as `phase_seq` with the robot's external torque: the joint torques predicted from the arm's motion
# by a dynamics model learned on normal clips (`detectors.ExternalTorque`), its residual scored per phase;
# `phase_mass` as `phase_ext` with the scene graph's relation mass (the `scene_mass` view) scored per phase.
# A fused model sees the sensor and dynamics blocks as one block per channel group of `sensor_channels`
# (`sensor.0` / `dynamics.0` joint torques, `sensor.1` / `dynamics.1` finger positions by default;
# `fused_blocks`), each its own evidence.
ALL = ("vision", "sensor", "scene_graph")
DETECTOR_NOTEBOOK = "03_train_autoencoder.ipynb"  # trains and scores one model, named by its `model` parameter


@dataclass(frozen=True)
class Model:
    """What a model name stands for: its `family` (autoencoder, fused, reference, rule, pixel), its input
    `blocks` (empty: parsed from the `+`-joined name), the function that builds its detector from the
    parameters (`build`, "module:function" called as build(p, model, {block: width}, progress), importable
    without running anything else), the notebook that trains it, and for a fused model how it scores a block
    (`scorer`: ae, knn, gauss). `learned`: fitted to normal clips (the rules are not); `exportable`: can be
    bundled for the live monitor; `views`: a fused model's views (`VIEWS`), scored beside its blocks."""
    family: str
    blocks: tuple = ()
    build: str = "madri_core.pipeline.detect:autoencoder"
    notebook: str = "03_train_autoencoder.ipynb"  # DETECTOR_NOTEBOOK
    scorer: str | None = None
    learned: bool = True
    exportable: bool = False
    views: tuple = ()


def _ae(blocks=()):
    return Model("autoencoder", blocks, exportable=True)


def _fused(scorer: str, blocks: tuple, views: tuple = ()):
    return Model("fused", blocks, "madri_core.pipeline.detect:fused", scorer=scorer, exportable=True, views=views)


_REFERENCE = Model("reference", ALL, "madri_core.pipeline.detect:reference")  # scikit-learn on the `all` features
_RULE = Model("rule", ("sensor",), "madri_core.pipeline.detect:rule", learned=False)
_PHASED = (PHASE, "vision", "sensor", "scene_graph", CONTEXT, SILENCE, DYNAMICS)

# Every model, in the order tables show them. A new detector is one file (its Detector subclass and a
# `build` function) and one line here; its name then runs in notebook 03, the sweep, the study and, where
# `exportable`, the live bundle. The rules are trivial reference scorers: the clip's time; the finger opening
# and the joint torques against their normal values at the clip's phase of the task (its action).
MODELS: dict[str, Model] = {
    "vision": _ae(), "vision+sensor": _ae(), "vision+scene_graph": _ae(), "vision+scene_graph_clean": _ae(),
    "all": _ae(ALL), "sensor": _ae(), "scene_graph": _ae(),
    "fused": _fused("ae", ("vision", "sensor", "scene_graph", SILENCE, DYNAMICS)),
    "phase_knn": _fused("knn", _PHASED),
    "phase_gauss": _fused("gauss", _PHASED),
    "phase_seq": _fused("gauss", _PHASED + (SEQUENCE,)),  # phase_gauss, and each clip predicted from the last
    "phase_ext": _fused("gauss", _PHASED + (SEQUENCE, EFFORT, MOTION)),  # phase_seq, and the external torque
    "phase_mass": _fused("gauss", _PHASED + (SEQUENCE, EFFORT, MOTION), (SCENE_MASS,)),  # and the relation mass
    "iforest": _REFERENCE, "ocsvm": _REFERENCE, "pca": _REFERENCE,
    "clip_time": Model("rule", (), "madri_core.pipeline.detect:rule", learned=False),
    "gripper_rule": _RULE, "torque_rule": _RULE,
    "pixel_baseline": Model("pixel", (), "madri_core.pipeline.pixel:build",
                            notebook="04_video_reconstruction_baseline.ipynb"),
}


def family(name: str) -> tuple[str, ...]:
    """The model names of one family, in table order."""
    return tuple(m for m, spec in MODELS.items() if spec.family == name)


def build(p: dict, model: str, blocks: dict, progress: bool = True):
    """The (unfitted) detector a model name stands for, configured from the parameters."""
    import importlib
    module, _, function = MODELS[model].build.partition(":")
    return getattr(importlib.import_module(module), function)(p, model, blocks, progress)


def import_detectors() -> None:
    """Import every registered model's module, so each Detector class is known to `Detector.load`."""
    import importlib
    for spec in MODELS.values():
        importlib.import_module(spec.build.partition(":")[0])


FEATURE_MODELS = family("autoencoder")
FUSED = family("fused")
REFERENCE = family("reference")
RULES = family("rule")
PIXEL, = family("pixel")
SCORERS = {m: MODELS[m].scorer for m in FUSED}  # how each fused model scores a block
COMBINERS = ("cauchy", "fisher", "bonferroni")  # how `fused` combines its blocks' p-values (detectors.combine_pvalues)
CALIBRATION_UNITS = ("participant", "recording")  # what the phase scorers' calibration folds deal out
MODEL_NAMES = tuple(MODELS)
LEARNED = tuple(m for m, spec in MODELS.items() if spec.learned)
EXPORTABLE = tuple(m for m, spec in MODELS.items() if spec.exportable)
ALIASES = {m: spec.blocks for m, spec in MODELS.items() if spec.family in ("autoencoder", "fused") and spec.blocks}


def parse(name: str) -> tuple[str, ...]:
    """The blocks of a model name, in canonical order: 'sensor+vision' -> ('vision', 'sensor')."""
    if name in MODELS and (MODELS[name].blocks or MODELS[name].family != "autoencoder"):
        return MODELS[name].blocks
    parts = [p for p in name.split("+") if p]
    if not parts:
        raise ValueError("a model needs at least one modality")
    unknown = [p for p in parts if p not in BLOCKS]
    if unknown:
        raise ValueError(f"unknown modality {unknown[0]!r} in {name!r}; known: {', '.join(BLOCKS)}")
    return tuple(b for b in BLOCKS if b in parts)


def metric_name(model: str) -> str:
    """MLflow refuses '+' in metric names: 'vision+sensor' -> 'vision-sensor'."""
    return model.replace("+", "-")


def sensor_group(i: int) -> str:
    """The name of the sensor block of channel group i (of `sensor_channels`) as the fused models see it."""
    return f"sensor.{i}"


def dynamics_group(i: int) -> str:
    """The name of the dynamics block of channel group i as the fused models see it."""
    return f"{DYNAMICS}.{i}"


def fused_blocks(names, sensor_groups: int) -> list[str]:
    """A fused model's blocks with `sensor` and `dynamics` split into their channel groups."""
    out = []
    for b in names:
        if b == Modality.SENSOR.value:
            out += [sensor_group(i) for i in range(sensor_groups)]
        elif b == DYNAMICS:
            out += [dynamics_group(i) for i in range(sensor_groups)]
        else:
            out.append(b)
    return out
