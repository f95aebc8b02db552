"""The data contract, defined once: what a dataset folder holds (docs/data-contract.md).
The simulator writes it (sim/writers.py, sim/dataset.py) and everything downstream reads it (ingest/)."""
from __future__ import annotations

from pathlib import Path

MANIFEST = "manifest.csv"
MANIFEST_COLUMNS = ("episode", "participant", "trial", "video", "video_start_s", "bag", "scene_graph", "labels",
                    "anomaly_type", "anomaly_onset_s", "duration_s", "scene_graph_clean", "scene")
MANIFEST_REQUIRED = ("episode", "participant", "video", "video_start_s")  # columns that must hold a value
MANIFEST_NUMERIC = ("video_start_s", "anomaly_onset_s", "duration_s")
MANIFEST_OPTIONAL = tuple(c for c in MANIFEST_COLUMNS if c not in MANIFEST_REQUIRED and c != "duration_s")
LABEL_COLUMNS = ("frame", "t_s", "action", "anomaly", "anomaly_type")

# an episode folder as the simulator lays it out (real recordings may name their files freely: the manifest points)
VIDEO = "video.mp4"
LABELS = "labels.csv"
SCENE_GRAPH = "scene_graph.json"
SCENE_GRAPH_CLEAN = "scene_graph_clean.json"
BAG_FORMATS = ("ros2", "ros1")
SIM_STATE = "sim_state.csv"  # the simulator's ground truth: nothing downstream may rely on these two
SIM_INFO = "info.json"

# scene-graph files: the simulator's triplet sidecar and OED's predictions (ingest/graphs.py)
SIDECAR_FORMAT = "madri-scene-graph/1"
OED_FORMAT = "oed/1"

# the robot's topics, as franka_ros publishes them
ARM_TOPIC = "/franka_state_controller/joint_states"
GRIPPER_TOPIC = "/franka_gripper/joint_states"
FRANKA_STATE_TOPIC = "/franka_state_controller/franka_states"
JOINT_STATE = "sensor_msgs/msg/JointState"
ARM_NAMES = tuple(f"panda_joint{i}" for i in range(1, 8))
FINGER_NAMES = ("panda_finger_joint1", "panda_finger_joint2")


def bag_path(folder: Path, fmt: str) -> Path:
    """ROS 2 bags are folders (metadata.yaml + .db3); ROS 1 bags are single files."""
    return Path(folder) / ("robot.bag" if fmt == "ros1" else "robot_bag")
