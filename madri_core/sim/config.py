"""Scene variations: everything about the lab that `simulate` may change, in one flat, validated record.

A scene file is YAML with any subset of the fields below (`simulate --scene my_lab.yaml`); unknown
keys, wrong types and out-of-range values are errors naming the file. The whole record is written to
the dataset's `dataset.json` and to every episode's `info.json`, and its `name` to the manifest's
`scene` column, so a user can train on one scene and test on another.

`None` means "drawn per trial as in the default lab" (camera jitter, lighting, the lamp's place).
"""
from __future__ import annotations

from dataclasses import asdict, dataclass, fields, replace
from pathlib import Path

from ..params import read_mapping

# Sample-to-sample noise of a real Panda's tau_J, Nm: the robust spread of first differences / sqrt(2) in the normal
# pick-and-place log (29.4 Hz) of the MADRI authors' public release (Ribeiro et al., "Multimodal Anomaly Detection for
# Human-Robot Interaction"; CITATION.cff)
REAL_TAU_J_NOISE = (0.13, 0.27, 0.11, 0.18, 0.02, 0.035, 0.027)


@dataclass(frozen=True)
class SceneConfig:
    name: str = "default"
    # camera (world metres, degrees); jittered per trial around these
    camera_eye: tuple = (1.9, 0.7, 1.6)
    camera_target: tuple = (0.35, -0.35, 0.9)
    fov: float = 58.0
    camera_jitter: float = 1.0  # scale of the per-trial jitter of pose and field of view (0: fixed camera)
    # lighting: None = drawn per trial
    light_direction: tuple | None = None
    light_color: tuple | None = None
    ambient: float | None = None
    diffuse: float | None = None
    # table layout: the box's (x, y) centre; the lamp's (x, y) (None: drawn per trial); extra clutter objects
    box_xy: tuple = (0.52, 0.24)
    lamp_xy: tuple | None = None
    clutter: int = 0  # extra static objects (cubes) on the table's far side
    # the person's appearance (None: each participant's own)
    person_height_scale: float = 1.0
    shirt: tuple | None = None
    skin: tuple | None = None
    # the robot
    robot_speed: float = 1.0  # scales every move's speed (2.0: moves take half as long)
    # the torque sensor: white noise per joint (Nm), a bias drifting as an Ornstein-Uhlenbeck process with
    # that stationary spread (Nm) and time constant (s), and the resolution of the reading (Nm)
    torque_noise: tuple = REAL_TAU_J_NOISE
    torque_bias: tuple = (0.2, 0.4, 0.2, 0.3, 0.05, 0.05, 0.05)
    torque_bias_tau_s: float = 20.0
    torque_quantum: float = 0.001
    # after a joint fault's safety stop the video goes on this long while the arm's topics stop (the paper's robot
    # shut down; its Fig. 5 has fewer multimodal than vision clips)
    fault_video_tail_s: float = 5.0
    # the share of joint faults that drive a joint against its limit (the rest lose torque; 0: every fault a torque loss)
    joint_limit_share: float = 0.0
    # keep the arm inside its joint limits by this margin (rad, in (0, 0.3]) in normal work: a handover point the
    # arm cannot reach within them is moved towards the robot until it can (the person hands over there) and no
    # joint is commanded past them. A real Panda stops at its limits (joint_position_limits_violation); a recording
    # labelled normal must never hold such a state
    joint_limit_margin: float = 0.05
    # the arm's commanded joint motion keeps within this share (in (0, 1]) of the Panda's joint speed limits
    # (2.175 rad/s on joints 1-4, 2.61 on 5-7, Franka's datasheet), as libfranka's rate limiter holds a motion
    # generator's commands: a move whose inverse kinematics asks for more (near a stretched elbow, P5's far
    # handovers) runs late and catches up in the next. A real Panda stops past them (joint_velocity_violation)
    joint_speed_limit: float = 0.95
    # the scene-graph generator (sim/scene_graph.py, GeneratorNoise): each true relation is missed at the
    # stationary rate `sg_miss_rate` in runs of `sg_miss_run` frames on average; an object's track drops out
    # (`sg_drop_rate`, runs of `sg_drop_run`) or is given a similar class (`sg_confuse_rate`, `sg_confuse_run`);
    # on average `sg_false_rate` false relations are alive at once, each for `sg_false_run` frames, scored
    # around `sg_false_score` (true ones around 0.8), both with `sg_score_jitter`
    sg_miss_rate: float = 0.2
    sg_miss_run: float = 45.0
    sg_drop_rate: float = 0.05
    sg_drop_run: float = 60.0
    sg_confuse_rate: float = 0.05
    sg_confuse_run: float = 45.0
    # two objects' tracks exchange identities (a tracker's ID switch): each pair of objects related in a frame
    # is swapped at stationary rate `sg_swap_rate`, in runs of `sg_swap_run` frames (0: off, the default)
    sg_swap_rate: float = 0.0
    sg_swap_run: float = 30.0
    sg_false_rate: float = 1.0
    sg_false_run: float = 30.0
    sg_false_score: float = 0.6
    sg_score_jitter: float = 0.12

    def validate(self, where: str = "scene") -> "SceneConfig":
        def err(key, msg):
            raise ValueError(f"{where}: {key}: {msg}")

        vecs = {"camera_eye": 3, "camera_target": 3, "light_direction": 3, "light_color": 3, "box_xy": 2,
                "lamp_xy": 2, "shirt": 3, "skin": 3, "torque_noise": 7, "torque_bias": 7}
        for f in fields(self):
            v = getattr(self, f.name)
            if f.name == "name":
                if not isinstance(v, str) or not v or any(c in v for c in ",\n/"):
                    err("name", f"must be a non-empty string without commas, slashes or newlines, got {v!r}")
                continue
            if f.name in vecs:
                if v is None and f.name not in ("camera_eye", "camera_target", "box_xy", "torque_noise", "torque_bias"):
                    continue
                if not isinstance(v, (list, tuple)) or len(v) != vecs[f.name] or not all(_num(x) for x in v):
                    err(f.name, f"must be a list of {vecs[f.name]} numbers, got {v!r}")
                if f.name in ("light_color", "shirt", "skin") and not all(0 <= x <= 1 for x in v):
                    err(f.name, f"colour components lie in [0, 1], got {v!r}")
                if f.name in ("torque_noise", "torque_bias") and min(v) < 0:
                    err(f.name, f"spreads are >= 0, got {v!r}")
                continue
            if f.name in ("ambient", "diffuse") and v is None:
                continue
            if f.name == "clutter":
                if not isinstance(v, int) or isinstance(v, bool) or not 0 <= v <= 8:
                    err("clutter", f"must be an integer in [0, 8], got {v!r}")
                continue
            if not _num(v):
                err(f.name, f"must be a number, got {v!r}")
            rate = f.name.endswith(("_rate", "_share")) and f.name != "sg_false_rate"
            if rate and not 0 <= v <= 1:
                err(f.name, f"is a probability in [0, 1], got {v}")
            if f.name.endswith("_run") and v < 1:
                err(f.name, f"is a mean run length in frames (>= 1), got {v}")
            if f.name in ("fov",) and not 10 <= v <= 150:
                err(f.name, f"must lie in [10, 150] degrees, got {v}")
            if f.name in ("robot_speed", "person_height_scale", "torque_bias_tau_s") and v <= 0:
                err(f.name, f"must be > 0, got {v}")
            if v < 0:
                err(f.name, f"must be >= 0, got {v}")
        if not 0 < self.joint_speed_limit <= 1:
            err("joint_speed_limit", f"must lie in (0, 1] (a share of the Panda's joint speed limits), got "
                f"{self.joint_speed_limit}")
        if not 0 < self.joint_limit_margin <= 0.3:
            err("joint_limit_margin", f"must lie in (0, 0.3] rad, got {self.joint_limit_margin}")
        if self.sg_false_score > 1:
            err("sg_false_score", f"is a confidence in [0, 1], got {self.sg_false_score}")
        if not 0.5 <= self.person_height_scale <= 1.5:
            err("person_height_scale", f"must lie in [0.5, 1.5], got {self.person_height_scale}")
        if not 0.25 <= self.robot_speed <= 4:
            err("robot_speed", f"must lie in [0.25, 4], got {self.robot_speed}")
        return self

    def as_dict(self) -> dict:
        return {k: (list(v) if isinstance(v, tuple) else v) for k, v in asdict(self).items()}

    def with_overrides(self, **kw) -> "SceneConfig":
        """Replace the fields given (None: keep), e.g. from command-line flags."""
        return replace(self, **{k: v for k, v in kw.items() if v is not None})


def _num(x) -> bool:
    return isinstance(x, (int, float)) and not isinstance(x, bool) and x == x and abs(x) != float("inf")


def load_scene(path: Path | str | None) -> SceneConfig:
    """A scene file (YAML mapping of SceneConfig fields), validated; None: the default lab."""
    if path is None:
        return SceneConfig().validate()
    path = Path(path)
    doc = read_mapping(path, "scene file")
    known = {f.name for f in fields(SceneConfig)}
    unknown = sorted(set(doc) - known)
    if unknown:
        raise ValueError(f"{path}: unknown scene field(s) {unknown}; known: {sorted(known)}")
    doc.setdefault("name", path.stem)
    doc = {k: (tuple(v) if isinstance(v, list) else v) for k, v in doc.items()}
    return SceneConfig(**doc).validate(str(path))


def scene_from_dict(d: dict) -> SceneConfig:
    """The record back from a dataset.json / info.json."""
    return SceneConfig(**{k: (tuple(v) if isinstance(v, list) else v) for k, v in d.items()}).validate()
