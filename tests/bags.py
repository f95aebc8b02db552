"""ROS bags the tests write: JointState streams at any rates and stamps, and franka_msgs/FrankaState
(a reduced definition carrying tau_J, registered from message text as a real franka_ros bag carries it)."""
from __future__ import annotations

from pathlib import Path

import numpy as np
from rosbags.typesys import Stores, get_types_from_msg, get_typestore

FRANKA_STATE_MSG = """std_msgs/Header header
float64[7] tau_J
float64[7] q
"""
FRANKA = "franka_msgs/msg/FrankaState"


def _store(fmt: str):
    store = get_typestore(Stores.ROS1_NOETIC if fmt == "ros1" else Stores.ROS2_HUMBLE)
    store.register(get_types_from_msg(FRANKA_STATE_MSG, FRANKA))
    return store


def write_bag(path: Path, streams: dict, fmt: str = "ros2", storage: str = "sqlite3") -> Path:
    """streams: topic -> (msgtype 'joint_state' | 'franka_state', stamps_s, values (N, C), field)."""
    if fmt == "ros1":
        from rosbags.rosbag1 import Writer
        writer, store = Writer(path), _store(fmt)
        ser = store.serialize_ros1
    else:
        from rosbags.rosbag2 import StoragePlugin, Writer
        plugin = StoragePlugin.MCAP if storage == "mcap" else StoragePlugin.SQLITE3
        writer, store = Writer(path, version=9, storage_plugin=plugin), _store(fmt)
        ser = store.serialize_cdr
    Header, Time = store.types["std_msgs/msg/Header"], store.types["builtin_interfaces/msg/Time"]
    hkw = {"seq": 0} if fmt == "ros1" else {}
    with writer:
        for topic, (kind, stamps, values, field) in streams.items():
            msgtype = FRANKA if kind == "franka_state" else "sensor_msgs/msg/JointState"
            conn = writer.add_connection(topic, msgtype, typestore=store)
            T = store.types[msgtype]
            for i, (t, v) in enumerate(zip(stamps, values)):
                ns = int(round(t * 1e9))
                header = Header(stamp=Time(sec=ns // 1_000_000_000, nanosec=ns % 1_000_000_000), frame_id="", **hkw)
                v = np.asarray(v, np.float64)
                if kind == "franka_state":
                    msg = T(header=header, tau_J=v, q=np.zeros(7))
                else:
                    arrays = {k: (v if k == field else np.zeros(len(v))) for k in ("position", "velocity", "effort")}
                    msg = T(header=header, name=[f"j{k}" for k in range(len(v))], **arrays)
                # bag receive time: in stamp order + 1 ms (the header stamp is what counts)
                writer.write(conn, ns + 1_000_000, ser(msg, msgtype))
    return path


def read_field(bag: Path, topic: str, field: str) -> tuple[np.ndarray, np.ndarray]:
    """(stamps s, values (samples, width)) of one topic:field, through the pipeline's reader."""
    from madri_core.ingest.sensors import read_streams
    s = read_streams(bag, [f"{topic}:{field}"])[0]
    return s.stamps, s.values


def sidecar_frames(path: Path) -> list[dict]:
    """The raw frames of a simulator sidecar (the file format itself: subjects other than the person,
    the scores as written), checked against its tag."""
    import json

    from madri_core.ingest.contract import SIDECAR_FORMAT
    doc = json.loads(Path(path).read_text())
    assert doc["format"] == SIDECAR_FORMAT
    return doc["frames"]
