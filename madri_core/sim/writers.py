"""The simulator's writers of the recording formats (the readers are ingest/'s, for simulated and real
recordings alike): H.264 MP4 through PyAV, ROS bags through rosbags, scene-graph sidecars, CSV."""
from __future__ import annotations

import csv
import json
from fractions import Fraction
from pathlib import Path

import av
import numpy as np
from rosbags.typesys import Stores, get_typestore

from ..ingest.contract import (ARM_NAMES, ARM_TOPIC, BAG_FORMATS, FINGER_NAMES, FRANKA_STATE_TOPIC, GRIPPER_TOPIC,
                               JOINT_STATE, SIDECAR_FORMAT)


class VideoWriter:
    """H.264 MP4 at a constant frame rate; frames are H x W x 3 uint8 RGB."""

    def __init__(self, path: Path, fps: int, width: int, height: int, crf: int = 20):
        if width % 2 or height % 2:
            raise ValueError(f"{path}: H.264 with yuv420p needs even sizes, got {width}x{height}")
        self.path = Path(path)
        self.container = av.open(str(self.path), mode="w")
        self.stream = self.container.add_stream("libx264", rate=fps)
        self.stream.width, self.stream.height = width, height
        self.stream.pix_fmt = "yuv420p"
        self.stream.time_base = Fraction(1, fps)
        # the same frames give the same bytes: one thread, and no macroblock-tree rate control (x264's mbtree
        # gives a different stream run to run even on one thread)
        self.stream.codec_context.thread_count = 1
        self.stream.options = {"crf": str(crf), "preset": "veryfast", "threads": "1", "x264-params": "mbtree=0"}
        self.n = 0

    def write(self, rgb: np.ndarray) -> None:
        frame = av.VideoFrame.from_ndarray(np.ascontiguousarray(rgb), format="rgb24")
        frame.pts = self.n
        for packet in self.stream.encode(frame):
            self.container.mux(packet)
        self.n += 1

    def close(self) -> None:
        for packet in self.stream.encode():
            self.container.mux(packet)
        self.container.close()


def _bag_writer(path: Path, fmt: str):
    """A rosbags writer of `fmt` at `path`, its typestore and the serializer of that format."""
    if fmt == "ros1":
        from rosbags.rosbag1 import Writer
        store = get_typestore(Stores.ROS1_NOETIC)
        return Writer(path), store, store.serialize_ros1
    from rosbags.rosbag2 import Writer
    store = get_typestore(Stores.ROS2_HUMBLE)
    return Writer(path, version=9), store, store.serialize_cdr


def _franka_fields(franka: dict, i: int, header, shapes: dict, Errors, no_errors) -> dict:
    """Sample i's FrankaState fields: the header, the errors (a joint reflex in reflex mode), the robot mode, and
    each other field from `franka` (zero when not given)."""
    from . import franka as franka_msgs
    kw = {}
    for name, width in shapes.items():
        if name == "header":
            kw[name] = header
        elif name in ("current_errors", "last_motion_errors"):
            reflex = int(franka["robot_mode"][i]) == franka_msgs.ROBOT_MODE_REFLEX
            kw[name] = Errors(**{**no_errors.__dict__, "joint_reflex": reflex}) if reflex else no_errors
        elif name == "robot_mode":
            kw[name] = int(franka["robot_mode"][i])
        elif width == 0:
            kw[name] = float(franka[name][i]) if name in franka else 0.0
        else:
            kw[name] = np.asarray(franka[name][i], np.float64) if name in franka else np.zeros(width, np.float64)
    return kw


def write_robot_bag(path: Path, fmt: str, stamps_ns, arm: dict, fingers: dict, franka: dict | None = None) -> None:
    """Write the arm's and the gripper's JointState streams and, given `franka`, the arm state on
    `/franka_state_controller/franka_states` as franka_msgs/FrankaState (its real definition, carried in the bag).

    stamps_ns: int nanoseconds on the recording's clock, one per sample; arm and fingers: dicts of
    `position`, `velocity`, `effort` arrays shaped (samples, joints); franka: FrankaState field -> (samples, width)
    arrays (or (samples,) for scalars); fields not given are zero."""
    if fmt not in BAG_FORMATS:
        raise ValueError(f"unknown bag format {fmt!r}; choose one of {BAG_FORMATS}")
    writer, store, serialize = _bag_writer(path, fmt)
    JointState = store.types[JOINT_STATE]
    Header, Time = store.types["std_msgs/msg/Header"], store.types["builtin_interfaces/msg/Time"]
    header_kw = {"seq": 0} if fmt == "ros1" and "seq" in Header.__dataclass_fields__ else {}
    if franka is not None:
        from . import franka as franka_msgs
        franka_msgs.register(store)
        State, Errors = store.types[franka_msgs.FRANKA_STATE], store.types[franka_msgs.ERRORS]
        no_errors = Errors(**{k: False for k in Errors.__dataclass_fields__})
        # field -> fixed array length (0: a scalar or a message), from the registered definition
        fields = store.fielddefs[franka_msgs.FRANKA_STATE][1]
        shapes = {name: (d[1][1] if d[0].name == "ARRAY" else 0) for name, d in fields}
    with writer:
        conns = {
            ARM_TOPIC: (writer.add_connection(ARM_TOPIC, JOINT_STATE, typestore=store), ARM_NAMES, arm),
            GRIPPER_TOPIC: (writer.add_connection(GRIPPER_TOPIC, JOINT_STATE, typestore=store), FINGER_NAMES, fingers),
        }
        if franka is not None:
            fconn = writer.add_connection(FRANKA_STATE_TOPIC, franka_msgs.FRANKA_STATE, typestore=store)
        for i, ns in enumerate(stamps_ns):
            ns = int(ns)
            stamp = Time(sec=ns // 1_000_000_000, nanosec=ns % 1_000_000_000)
            if fmt == "ros1" and header_kw:
                header_kw["seq"] = i
            header = Header(stamp=stamp, frame_id="", **header_kw)
            for topic, (conn, names, data) in conns.items():
                msg = JointState(
                    header=header, name=list(names),
                    position=np.asarray(data["position"][i], dtype=np.float64),
                    velocity=np.asarray(data["velocity"][i], dtype=np.float64),
                    effort=np.asarray(data["effort"][i], dtype=np.float64))
                writer.write(conn, ns, serialize(msg, JOINT_STATE))
            if franka is not None:
                msg = State(**_franka_fields(franka, i, header, shapes, Errors, no_errors))
                writer.write(fconn, ns, serialize(msg, franka_msgs.FRANKA_STATE))


def write_csv(path: Path, header, rows) -> None:
    with open(path, "w", newline="") as f:
        w = csv.writer(f)
        w.writerow(header)
        w.writerows(rows)


def write_scene_graph(path: Path, fps: int, frame_t, video_start: float, graphs) -> None:
    """A sidecar: per frame its index, seconds from the first frame and [subject, predicate, object, score]."""
    frames = [{"frame": i, "t_s": round(t - video_start, 6), "triplets": [list(x) for x in g]}
              for i, (t, g) in enumerate(zip(frame_t, graphs))]
    with open(path, "w") as f:
        json.dump({"format": SIDECAR_FORMAT, "fps": fps, "frames": frames}, f, separators=(",", ":"))
