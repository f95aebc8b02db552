"""Modalities are names, not branches: one name per feature block, a model is a `+`-joined set."""
from __future__ import annotations

from enum import Enum


class Modality(str, Enum):
    VISION = "vision"  # Swin3D features, head removed
    SENSOR = "sensor"  # joint torques + finger positions, K bins max-pooled
    SCENE_GRAPH = "scene_graph"  # objects x predicates, noisy generator output
    SCENE_GRAPH_CLEAN = "scene_graph_clean"  # the simulator's true relations (simulated data only)


# blocks derived from the recording: the online-decoded script position (`phase`, what the fused models condition
# on, unscored), the seconds spent in it (`context`), each stream's longest gap (`silence`, a watchdog) and each
# sensor channel's fast motion at its own rate (`dynamics`: impacts and steps that max-pooled bins hide)
PHASE, CONTEXT, SILENCE, DYNAMICS = "phase", "context", "silence", "dynamics"
BLOCKS = tuple(m.value for m in Modality) + (PHASE, CONTEXT, SILENCE, DYNAMICS)
# blocks whose columns share one unit (a relation's confidence in [0, 1]): the phase scorers compare them as they
# are, not standardised, so a relation that normal clips seldom show (a detector's false positive) cannot
# outweigh many that vanish at once (the person left)
SHARED_UNIT = (Modality.SCENE_GRAPH.value, Modality.SCENE_GRAPH_CLEAN.value)
# `all` is every real-world modality: the noisy graph, as a generator would give it. The fused models see the
# same blocks, each scored on its own and turned into a calibrated p-value, combined (detectors.FusedDetector):
# `fused` by one autoencoder a block, `phase_knn` / `phase_gauss` by the distance to normal clips of the same
# decoded phase (k nearest neighbours / a Gaussian), with the time in phase; every one with the watchdog.
# A fused model sees the sensor and dynamics blocks as one block per channel group of `sensor_channels`
# (`sensor.0` / `dynamics.0` joint torques, `sensor.1` / `dynamics.1` finger positions by default;
# `fused_blocks`), each its own evidence.
ALIASES = {"all": ("vision", "sensor", "scene_graph"),
           "fused": ("vision", "sensor", "scene_graph", SILENCE, DYNAMICS),
           "phase_knn": (PHASE, "vision", "sensor", "scene_graph", CONTEXT, SILENCE, DYNAMICS),
           "phase_gauss": (PHASE, "vision", "sensor", "scene_graph", CONTEXT, SILENCE, DYNAMICS)}
FEATURE_MODELS = ("vision", "vision+sensor", "vision+scene_graph", "vision+scene_graph_clean", "all",
                  "sensor", "scene_graph")
REFERENCE = ("iforest", "ocsvm", "pca")  # scikit-learn detectors on the `all` features
# trivial reference scorers: the clip's time; the finger opening and the joint torques against their normal
# values at the clip's phase of the task (its action)
RULES = ("clip_time", "gripper_rule", "torque_rule")
PIXEL = "pixel_baseline"
FUSED = ("fused", "phase_knn", "phase_gauss")
SCORERS = {"fused": "ae", "phase_knn": "knn", "phase_gauss": "gauss"}  # how each fused model scores a block
COMBINERS = ("cauchy", "fisher", "bonferroni")  # how `fused` combines its blocks' p-values (detectors.combine_pvalues)
MODEL_NAMES = FEATURE_MODELS + FUSED + REFERENCE + RULES + (PIXEL,)
LEARNED = FEATURE_MODELS + FUSED + REFERENCE + (PIXEL,)


def parse(name: str) -> tuple[str, ...]:
    """The blocks of a model name, in canonical order: 'sensor+vision' -> ('vision', 'sensor')."""
    if name in ALIASES:
        return ALIASES[name]
    if name in REFERENCE:
        return ALIASES["all"]
    if name in RULES:
        return () if name == "clip_time" else ("sensor",)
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
