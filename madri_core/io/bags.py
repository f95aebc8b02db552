"""ROS bags with the topics of a real Franka Panda setup, written and read with rosbags."""
from __future__ import annotations

from pathlib import Path

import numpy as np
from rosbags.highlevel import AnyReader
from rosbags.typesys import Stores, get_typestore

ARM_TOPIC = "/franka_state_controller/joint_states"
GRIPPER_TOPIC = "/franka_gripper/joint_states"
JOINT_STATE = "sensor_msgs/msg/JointState"
ARM_NAMES = [f"panda_joint{i}" for i in range(1, 8)]
FINGER_NAMES = ["panda_finger_joint1", "panda_finger_joint2"]
BAG_FORMATS = ("ros2", "ros1")


def bag_path(folder: Path, fmt: str) -> Path:
    """ROS 2 bags are folders (metadata.yaml + .db3); ROS 1 bags are single files."""
    return folder / ("robot.bag" if fmt == "ros1" else "robot_bag")


def write_joint_states(path: Path, fmt: str, stamps_ns, arm: dict, fingers: dict) -> None:
    """Write the arm's and the gripper's JointState streams.

    stamps_ns: int nanoseconds on the recording's clock, one per sample; arm and fingers: dicts of
    `position`, `velocity`, `effort` arrays shaped (samples, joints)."""
    if fmt not in BAG_FORMATS:
        raise ValueError(f"unknown bag format {fmt!r}; choose one of {BAG_FORMATS}")
    if fmt == "ros1":
        from rosbags.rosbag1 import Writer
        store = get_typestore(Stores.ROS1_NOETIC)
        writer, serialize = Writer(path), store.serialize_ros1
    else:
        from rosbags.rosbag2 import Writer
        store = get_typestore(Stores.ROS2_HUMBLE)
        writer, serialize = Writer(path, version=9), store.serialize_cdr
    JointState = store.types[JOINT_STATE]
    Header, Time = store.types["std_msgs/msg/Header"], store.types["builtin_interfaces/msg/Time"]
    header_kw = {"seq": 0} if fmt == "ros1" and "seq" in Header.__dataclass_fields__ else {}
    with writer:
        conns = {
            ARM_TOPIC: (writer.add_connection(ARM_TOPIC, JOINT_STATE, typestore=store), ARM_NAMES, arm),
            GRIPPER_TOPIC: (writer.add_connection(GRIPPER_TOPIC, JOINT_STATE, typestore=store), FINGER_NAMES, fingers),
        }
        for i, ns in enumerate(stamps_ns):
            ns = int(ns)
            stamp = Time(sec=ns // 1_000_000_000, nanosec=ns % 1_000_000_000)
            for topic, (conn, names, data) in conns.items():
                if fmt == "ros1" and header_kw:
                    header_kw["seq"] = i
                msg = JointState(
                    header=Header(stamp=stamp, frame_id="", **header_kw), name=list(names),
                    position=np.asarray(data["position"][i], dtype=np.float64),
                    velocity=np.asarray(data["velocity"][i], dtype=np.float64),
                    effort=np.asarray(data["effort"][i], dtype=np.float64))
                writer.write(conn, ns, serialize(msg, JOINT_STATE))


def read_joint_states(path: Path, topic: str, field: str) -> tuple[np.ndarray, np.ndarray]:
    """(stamps in s from header.stamp, values shaped (samples, joints)) of one JointState field."""
    path = Path(path)
    stamps, values = [], []
    with AnyReader([path], default_typestore=get_typestore(Stores.ROS2_HUMBLE)) as reader:
        conns = [c for c in reader.connections if c.topic == topic]
        if not conns:
            raise ValueError(f"{path}: no topic {topic!r} (has {sorted({c.topic for c in reader.connections})})")
        for conn, _, raw in reader.messages(connections=conns):
            msg = reader.deserialize(raw, conn.msgtype)
            stamps.append(msg.header.stamp.sec + msg.header.stamp.nanosec * 1e-9)
            values.append(np.asarray(getattr(msg, field), dtype=np.float64))
    return np.asarray(stamps), np.asarray(values)
