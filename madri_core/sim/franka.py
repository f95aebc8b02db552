"""The Panda's sensors as franka_ros records them: the measurement model of the joint torques, and the
`franka_msgs/FrankaState` message with its real definition (franka_ros, franka_msgs/msg/), registered
into a rosbags typestore so the bag carries the definition like a real recording.

Measured torque = the motor torque PyBullet applied + a bias drifting as an Ornstein-Uhlenbeck process
+ white noise, rounded to the sensor's resolution (magnitudes: `config.SceneConfig`, defaults from a
real Panda's log). The external torque estimate (`tau_ext_hat_filtered`) = the torques the contacts and a held
body's weight exert at the joints (world.external_load) + the measured torque's error (a Panda
estimates it as the measured torque less its dynamics model's, so the sensor's bias and noise stay in it),
through a first-order low-pass filter of `EXT_TORQUE_FILTER_S` (franka_ros does not document its filter; this
time constant is the simulator's assumption)."""
from __future__ import annotations

import numpy as np
from rosbags.typesys import get_types_from_msg

FRANKA_STATE = "franka_msgs/msg/FrankaState"
ERRORS = "franka_msgs/msg/Errors"

ERRORS_MSG = "\n".join(f"bool {name}" for name in (
    "joint_position_limits_violation", "cartesian_position_limits_violation", "self_collision_avoidance_violation",
    "joint_velocity_violation", "cartesian_velocity_violation", "force_control_safety_violation", "joint_reflex",
    "cartesian_reflex", "max_goal_pose_deviation_violation", "max_path_pose_deviation_violation",
    "cartesian_velocity_profile_safety_violation", "joint_position_motion_generator_start_pose_invalid",
    "joint_motion_generator_position_limits_violation", "joint_motion_generator_velocity_limits_violation",
    "joint_motion_generator_velocity_discontinuity", "joint_motion_generator_acceleration_discontinuity",
    "cartesian_position_motion_generator_start_pose_invalid", "cartesian_motion_generator_elbow_limit_violation",
    "cartesian_motion_generator_velocity_limits_violation", "cartesian_motion_generator_velocity_discontinuity",
    "cartesian_motion_generator_acceleration_discontinuity", "cartesian_motion_generator_elbow_sign_inconsistent",
    "cartesian_motion_generator_start_elbow_invalid", "cartesian_motion_generator_joint_position_limits_violation",
    "cartesian_motion_generator_joint_velocity_limits_violation",
    "cartesian_motion_generator_joint_velocity_discontinuity",
    "cartesian_motion_generator_joint_acceleration_discontinuity",
    "cartesian_position_motion_generator_invalid_frame", "force_controller_desired_force_tolerance_violation",
    "controller_torque_discontinuity", "start_elbow_sign_inconsistent", "communication_constraints_violation",
    "power_limit_violation", "joint_p2p_insufficient_torque_for_planning", "tau_j_range_violation",
    "instability_detected")) + "\n"

FRANKA_STATE_MSG = """std_msgs/Header header
float64[6] cartesian_collision
float64[6] cartesian_contact
float64[7] q
float64[7] q_d
float64[7] dq
float64[7] dq_d
float64[7] theta
float64[7] dtheta
float64[7] tau_J
float64[7] dtau_J
float64[7] tau_J_d
float64[6] K_F_ext_hat_K
float64[2] elbow
float64[2] elbow_d
float64[7] joint_collision
float64[7] joint_contact
float64[6] O_F_ext_hat_K
float64[7] tau_ext_hat_filtered
float64 m_ee
float64[3] F_x_Cee
float64[9] I_ee
float64 m_load
float64[3] F_x_Cload
float64[9] I_load
float64 m_total
float64[3] F_x_Ctotal
float64[9] I_total
float64[16] O_T_EE
float64[16] O_T_EE_d
float64[16] F_T_EE
float64[16] EE_T_K
float64 time
float64 control_command_success_rate
uint8 ROBOT_MODE_OTHER=0
uint8 ROBOT_MODE_IDLE=1
uint8 ROBOT_MODE_MOVE=2
uint8 ROBOT_MODE_GUIDING=3
uint8 ROBOT_MODE_REFLEX=4
uint8 ROBOT_MODE_USER_STOPPED=5
uint8 ROBOT_MODE_AUTOMATIC_ERROR_RECOVERY=6
uint8 robot_mode
franka_msgs/Errors current_errors
franka_msgs/Errors last_motion_errors
"""
ROBOT_MODE_MOVE, ROBOT_MODE_REFLEX = 2, 4
EXT_TORQUE_FILTER_S = 0.02  # s, the external torque estimate's low-pass time constant
HAND_MASS = 0.73  # kg, the Franka Hand (m_ee)


def register(store) -> None:
    """Add franka_msgs/Errors and franka_msgs/FrankaState to a rosbags typestore."""
    types = get_types_from_msg(ERRORS_MSG, ERRORS)
    types.update(get_types_from_msg(FRANKA_STATE_MSG, FRANKA_STATE))
    store.register(types)


def measure_torques(tau: np.ndarray, t: np.ndarray, noise, bias, bias_tau_s: float, quantum: float,
                    rng: np.random.Generator) -> tuple[np.ndarray, np.ndarray]:
    """(measured torques, the bias that drifted under them), both (samples, joints).

    noise, bias: per joint, Nm (white-noise sigma; the bias's stationary spread); the bias follows an
    Ornstein-Uhlenbeck process with time constant `bias_tau_s`, started from its stationary law."""
    tau = np.asarray(tau, np.float64)
    n, j = tau.shape
    noise, bias = np.broadcast_to(np.asarray(noise, float), (j,)), np.broadcast_to(np.asarray(bias, float), (j,))
    zw = rng.standard_normal((n, 2, j))  # sample k's draws next to each other: a longer run shares the prefix
    z, w = zw[:, 0], zw[:, 1]
    b = np.empty((n, j))
    if n:
        b[0] = bias * z[0]
        a = np.exp(-np.diff(np.asarray(t, float)) / bias_tau_s)
        for k in range(1, n):
            b[k] = a[k - 1] * b[k - 1] + bias * np.sqrt(1 - a[k - 1] ** 2) * z[k]
    y = tau + b + noise * w
    if quantum > 0:
        y = np.round(y / quantum) * quantum
    return y, b


def estimate_external_torques(tau_ext: np.ndarray, t: np.ndarray, error: np.ndarray,
                              filter_s: float = EXT_TORQUE_FILTER_S) -> np.ndarray:
    """`tau_ext_hat_filtered` per sample (samples, joints): the true external joint torques plus the torque
    sensor's error (measured - applied), low-passed with time constant `filter_s` (first order, started at the
    first sample)."""
    x = np.asarray(tau_ext, np.float64) + np.asarray(error, np.float64)
    t = np.asarray(t, np.float64)
    y = np.empty_like(x)
    if len(x):
        y[0] = x[0]
        a = 1.0 - np.exp(-np.diff(t) / filter_s)
        for k in range(1, len(x)):
            y[k] = y[k - 1] + a[k - 1] * (x[k] - y[k - 1])
    return y
