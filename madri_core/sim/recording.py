"""What an episode records (the writers' input, sim/writers.py) and the checks of its physics against the Panda's
limits that go into its info.json."""
from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from .world import GRASP_LINK, JOINT_LOWER, JOINT_UPPER, MAX_JOINT_SPEED


@dataclass
class Recording:
    """Everything the writers need; times in seconds from the start of the bag."""

    sensor_t: list = field(default_factory=list)
    q: list = field(default_factory=list)
    dq: list = field(default_factory=list)
    tau: list = field(default_factory=list)
    q_d: list = field(default_factory=list)  # the controller's targets
    dq_d: list = field(default_factory=list)
    wrench: list = field(default_factory=list)  # external force and moment on the hand (base frame)
    tau_ext: list = field(default_factory=list)  # the external forces' torques at the 7 arm joints
    ee_pose: list = field(default_factory=list)  # 4x4 end-effector pose, column-major (franka's O_T_EE)
    robot_mode: list = field(default_factory=list)
    finger_q: list = field(default_factory=list)
    finger_dq: list = field(default_factory=list)
    finger_tau: list = field(default_factory=list)
    frame_t: list = field(default_factory=list)
    actions: list = field(default_factory=list)
    anomalous: list = field(default_factory=list)
    graphs: list = field(default_factory=list)
    poses: list = field(default_factory=list)  # per frame: cup xyz, grasp point xyz, person xyz
    anomaly_onset_t: float | None = None
    truncated: bool = False
    info: dict = field(default_factory=dict)

    def add_joint_state(self, t: float, world, q_d, dq_d, held, robot_mode: int) -> None:
        """One sample of the arm's topics at `t`: the joints' state, the controller's targets `q_d`, `dq_d`, the
        external wrench on the hand (`held`: the body the gripper holds, or None), the end effector's pose and the
        robot's mode."""
        q, dq, tau, fq, fdq, ftau = world.arm_state()
        self.sensor_t.append(t)
        self.q.append(q)
        self.dq.append(dq)
        self.tau.append(tau)
        self.q_d.append(np.array(q_d, float))
        self.dq_d.append(np.asarray(dq_d, float))
        wrench, tau_ext = world.external_load(held, np.r_[q, fq])
        self.wrench.append(wrench)
        self.tau_ext.append(tau_ext)
        self.ee_pose.append(world.ee_matrix())
        self.robot_mode.append(robot_mode)
        self.finger_q.append(fq)
        self.finger_dq.append(fdq)
        self.finger_tau.append(ftau)


def final_state(world, camera, rec: Recording, planned_end_s: float) -> dict:
    """Where the episode left the cup, the gripper and the fingers, the camera it was seen with, and its joints
    against the Panda's limits (info.json)."""
    q, dq, tau, fq, *_ = world.arm_state()
    return {"cup_final": world.pose(world.cup)[0].round(4).tolist(),
            "grasp_point_final": world.pose(world.robot, GRASP_LINK)[0].round(4).tolist(),
            "fingers_final": fq.round(5).tolist(),
            "camera": {"eye": np.round(camera.eye, 5).tolist(), "target": np.round(camera.target, 5).tolist(),
                       "fov": round(float(camera.fov), 4)},
            "planned_end_s": round(planned_end_s, 4),
            # how far each joint went past its limit over the recording (rad; 0: inside it throughout)
            "joint_limit_excursion_rad": joint_limit_excursion(rec.q).round(4).tolist(),
            # each joint's fastest sampled speed as a share of the Panda's limit (above 1: a real Panda stops)
            "joint_speed_ratio": joint_speed_ratio(rec.sensor_t, rec.q).round(3).tolist()}


def joint_limit_excursion(q) -> np.ndarray:
    """Per joint, the largest distance by which the samples `q` (n, 7) pass the Panda's joint limits (0 if never)."""
    q = np.asarray(q, float).reshape(-1, 7)
    if not len(q):
        return np.zeros(7)
    return np.maximum(np.maximum(q - np.array(JOINT_UPPER), np.array(JOINT_LOWER) - q).max(0), 0.0)


def joint_speed_ratio(t, q) -> np.ndarray:
    """Per joint, the fastest speed between consecutive samples `q` (n, 7) at times `t`, as a share of the Panda's
    joint velocity limit (0 with fewer than two samples)."""
    t, q = np.asarray(t, float), np.asarray(q, float).reshape(-1, 7)
    if len(q) < 2:
        return np.zeros(7)
    return (np.abs(np.diff(q, axis=0)) / np.diff(t)[:, None]).max(0) / np.array(MAX_JOINT_SPEED)
