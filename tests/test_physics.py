"""Each failure has the signature its physics gives it."""
import numpy as np
import pandas as pd
import pytest

from madri_core.ingest.contract import ARM_TOPIC, FRANKA_STATE_TOPIC, GRIPPER_TOPIC
from madri_core.sim.dataset import measured_torques
from madri_core.sim.episode import SENSOR_TAIL_S, simulate
from madri_core.sim.participants import plan_episodes, with_anomaly
from madri_core.sim.world import TABLE_TOP

from .bags import read_field as read_joint_states
from .bags import sidecar_frames as read_sidecar
from .conftest import episode_info, row_of


def _state(smoke, row) -> pd.DataFrame:
    return pd.read_csv(smoke / row["video"].replace("video.mp4", "sim_state.csv"))


def test_dropped_cup_ends_below_the_gripper_on_the_table_or_floor(smoke, manifest):
    row = row_of(manifest, "drop_cup")
    st = _state(smoke, row)
    onset = float(row["anomaly_onset_s"])
    carried = st[(st["t_s"] < onset - 0.1) & (st["t_s"] > onset - 0.5)]
    gap = st["grasp_z"] - st["cup_z"]
    assert np.all(np.abs(carried["grasp_z"] - carried["cup_z"] - gap[carried.index].mean()) < 0.01)
    falling = st[(st["t_s"] >= onset) & (st["t_s"] < onset + 0.7)]
    assert gap[falling.index].max() > gap[carried.index].mean() + 0.05  # it fell away from the fingers
    final = st.iloc[-1]
    supports = {"floor": 0.0, "table": TABLE_TOP, "box": TABLE_TOP + 0.1}
    assert min(abs(final["cup_z"] - z) for z in supports.values()) < 0.03, final["cup_z"]
    assert final["grasp_z"] > final["cup_z"] + 0.05


def test_collision_shows_as_a_torque_spike(smoke, manifest):
    """Against its twin — the same episode and seed with the lamp out of the way, through the same sensor
    model and noise — the measured torques are the same until the arm touches the lamp, then jump."""
    row = row_of(manifest, "collision")
    spec = next(s for s in plan_episodes("smoke", 0) if s.episode == row["episode"])
    twin = simulate(with_anomaly(spec, None), lambda rgb: None)
    twin_tau, _ = measured_torques(twin, spec)
    t, tau = read_joint_states(smoke / row["bag"], ARM_TOPIC, "effort")
    t = t - float(row["video_start_s"])
    n = min(len(t), len(twin_tau))
    diff = np.abs(tau[:n] - twin_tau[:n]).max(1)
    onset = float(row["anomaly_onset_s"])
    assert diff[t[:n] < onset - 0.1].max() < 0.5
    assert diff[(t[:n] >= onset - 0.05)].max() > 10.0  # Nm


def _external_torque(smoke, row) -> tuple[np.ndarray, np.ndarray]:
    t, v = read_joint_states(smoke / row["bag"], FRANKA_STATE_TOPIC, "tau_ext_hat_filtered")
    return t - float(row["video_start_s"]), v


def test_the_external_torque_estimate_is_the_sensors_error_until_the_collision_then_jumps(smoke, manifest):
    """`tau_ext_hat_filtered` holds the cup's weight and the torque sensor's error (about 1 Nm each) before the
    arm touches the lamp, and the contact's torque (tens of Nm) after."""
    row = row_of(manifest, "collision")
    t, ext = _external_torque(smoke, row)
    onset = float(row["anomaly_onset_s"])
    assert np.abs(ext[t < onset - 0.1]).max() < 3.0
    assert np.abs(ext[t >= onset - 0.05]).max() > 10.0  # Nm


def test_the_external_torque_estimate_loses_the_cups_weight_when_it_drops(smoke, manifest):
    """The held cup's weight (0.3 kg, about 1 Nm at the shoulder and the elbow) is in the estimate while the robot
    carries it and gone once it fell."""
    row = row_of(manifest, "drop_cup")
    t, ext = _external_torque(smoke, row)
    onset = float(row["anomaly_onset_s"])
    held = ext[(t > onset - 0.5) & (t < onset - 0.05)].mean(0)
    gone = ext[(t > onset + 0.6) & (t < onset + 1.5)].mean(0)
    assert np.hypot(*(held - gone)[[1, 3]]) > 1.0  # joints 2 and 4
    assert np.abs(held - gone)[4:].max() < 0.5  # the wrist joints barely carry it


def test_joint_fault_stops_the_arm_and_its_data_while_the_video_goes_on(smoke, manifest):
    """As in the paper's recordings: after the safety stop the robot's topics report the reflex for a moment
    and stop; the video goes on for the scene's fault_video_tail_s (the person reacting)."""
    row = row_of(manifest, "joint_fault")
    info = episode_info(smoke, row)
    tail = info["scene"]["fault_video_tail_s"]
    assert info["truncated"] and 0 < info["reflex_s"] - info["anomaly_onset_s"] < 1.0
    assert float(row["duration_s"]) == pytest.approx(info["reflex_s"] + tail, abs=0.1)
    assert info["sensor_end_s"] == pytest.approx(info["reflex_s"] + SENSOR_TAIL_S, abs=0.04)
    for topic in (ARM_TOPIC, GRIPPER_TOPIC, FRANKA_STATE_TOPIC):
        field = "tau_J" if topic == FRANKA_STATE_TOPIC else "position"
        t, _ = read_joint_states(smoke / row["bag"], topic, field)
        assert t[-1] - float(row["video_start_s"]) == pytest.approx(info["sensor_end_s"], abs=1e-6)
    t, mode = read_joint_states(smoke / row["bag"], FRANKA_STATE_TOPIC, "robot_mode")
    t = t - float(row["video_start_s"])
    assert set(mode[t < info["reflex_s"] - 0.01, 0]) == {2} and set(mode[t > info["reflex_s"] + 0.01, 0]) == {4}
    t, q = read_joint_states(smoke / row["bag"], ARM_TOPIC, "position")
    _, tau = read_joint_states(smoke / row["bag"], FRANKA_STATE_TOPIC, "tau_J_d")  # the motor torque applied
    t = t - float(row["video_start_s"])
    j = info["fault_joint"] - 1
    # the faulty joint's motor torque collapses to the fault's remaining share between the fault and the brakes
    window = (t > info["anomaly_onset_s"] + 0.01) & (t < info["reflex_s"])
    assert window.any() and np.abs(tau[window, j]).max() <= (info["fault_keep"] + 0.01) * (87 if j < 4 else 12)
    # the video goes on: frames after the stop exist and keep the action the robot stopped in
    labels = pd.read_csv(smoke / row["labels"], keep_default_na=False)
    after = labels[labels.t_s > info["reflex_s"] + 0.1]
    assert len(after) >= 15 * (tail - 0.2) and after.action.nunique() == 1 and after.anomaly.all()


def test_joint_limit_fault_holds_the_joint_at_its_limit_with_the_torque_saturated_until_the_stop():
    """The paper's other torque case (SceneConfig.joint_limit_share): a wrong command drives a loaded joint past
    its limit; the joint stops there with its motor at its torque limit, which trips the safety stop; then the
    arm's data stop and the video goes on, as for the torque loss."""
    import dataclasses

    from madri_core.sim.failures import LIMIT_REFLEX_S
    from madri_core.sim.world import JOINT_LOWER, JOINT_UPPER, MAX_TORQUE
    spec = with_anomaly(plan_episodes("smoke", 0)[2], "joint_fault")
    spec = dataclasses.replace(spec, scene=dataclasses.replace(spec.scene, joint_limit_share=1.0))
    rec = simulate(spec, lambda rgb: None)
    info, onset = rec.info, rec.anomaly_onset_t
    j = info["fault_joint"] - 1
    assert info["fault_variant"] == "joint_limit" and info["fault_reflex"] == "torque_saturated_at_limit"
    assert info["fault_limit_rad"] in (JOINT_LOWER[j], JOINT_UPPER[j])
    t, q, tau = np.asarray(rec.sensor_t), np.asarray(rec.q)[:, j], np.asarray(rec.tau)[:, j]
    sign = 1.0 if info["fault_limit_rad"] == JOINT_UPPER[j] else -1.0
    at_limit = sign * (q - info["fault_limit_rad"]) > -0.01
    saturated = np.abs(tau) >= 0.99 * MAX_TORQUE[j]
    assert not at_limit[t < onset].any() and at_limit[t >= onset].any()
    assert not (np.abs(tau[t < onset]) >= 0.9 * MAX_TORQUE[j]).any()  # the task never needs that much
    # held at the limit and saturated for the reflex's time (at 30 Hz: >= 3 samples) up to the stop (on the way
    # the motor may saturate too, fighting the inverse kinematics of the other joints)
    held = saturated & at_limit
    assert held.sum() >= int(LIMIT_REFLEX_S * 30) - 1
    first, last = t[held].min(), t[held].max()
    assert onset < first < info["reflex_t"] <= first + LIMIT_REFLEX_S + 0.05 and info["reflex_t"] - last < 0.04
    assert (held[(t >= first) & (t <= last)]).all()  # one run, not bursts
    assert t[-1] == pytest.approx(info["reflex_t"] + SENSOR_TAIL_S, abs=0.05)  # the arm's data stop
    assert rec.frame_t[-1] >= info["reflex_t"] + spec.scene.fault_video_tail_s - 0.1  # the video goes on


def test_without_a_joint_limit_share_the_joint_fault_is_the_torque_loss():
    from madri_core.sim.episode import Episode
    ep = Episode(with_anomaly(plan_episodes("smoke", 0)[2], "joint_fault"))
    try:
        assert ep.failure.variant == "torque_loss" and "fault_variant" not in ep.rec.info
        assert 0.02 <= ep.rec.info["fault_keep"] <= 0.2
    finally:
        ep.world.close()


def test_failed_handover_opens_the_fingers_before_the_person_holds_the_cup_and_it_falls(smoke, manifest):
    row = row_of(manifest, "failed_handover")
    info = episode_info(smoke, row)
    onset = float(row["anomaly_onset_s"])
    assert info["handover_failure"] in ("early_release", "not_taken") and "taken_back_s" not in info
    assert info["released_s"] == pytest.approx(onset) and [g["ok"] for g in info["grasps"]] == [True, True]
    t, fingers = read_joint_states(smoke / row["bag"], GRIPPER_TOPIC, "position")
    t = t - float(row["video_start_s"])
    width = fingers.sum(1)
    assert width[(t > onset - 0.5) & (t < onset)].max() < 0.07  # closed on the 6 cm cup until the release
    assert width[(t > onset + 0.6)].min() > 0.075  # then open
    st = _state(smoke, row)
    held = st[(st.t_s > onset - 0.5) & (st.t_s < onset)]
    assert (held.grasp_z - held.cup_z).std() < 0.005  # carried in the fingers up to the onset
    final = st.iloc[-1]
    assert final.cup_z < held.cup_z.min() - 0.1 and min(abs(final.cup_z - z) for z in (0.0, TABLE_TOP)) < 0.03
    # in every normal episode the person takes the cup back before the robot lets go
    for _, normal in manifest[manifest["anomaly_type"] == ""].iterrows():
        assert "taken_back_s" in episode_info(smoke, normal)


def test_failed_grasp_closes_the_fingers_on_nothing(smoke, manifest):
    row = row_of(manifest, "failed_grasp")
    info = episode_info(smoke, row)
    assert info["grasps"][0]["ok"] is False
    t, fingers = read_joint_states(smoke / row["bag"], GRIPPER_TOPIC, "position")
    assert fingers.sum(1).min() < 0.002  # closed: under 2 mm between the fingers
    st = _state(smoke, row)
    assert st.iloc[-1]["cup_z"] < TABLE_TOP + 0.05  # the cup fell from the person's hand
    for _, normal in manifest[manifest["anomaly_type"] == ""].iterrows():
        _, f = read_joint_states(smoke / normal["bag"], GRIPPER_TOPIC, "position")
        assert f.sum(1).min() > 0.03  # normal grasps close on the 6 cm cup


def _people(graph_frames):
    return [any(t[0] == "person" and t[2] == "person" for t in f["triplets"]) for f in graph_frames]


def test_extra_person_appears_in_view_and_in_the_scene_graph(smoke, manifest):
    row = row_of(manifest, "extra_person")
    frames = read_sidecar(smoke / row["scene_graph_clean"])
    onset = int(round(float(row["anomaly_onset_s"]) * 15))
    seen = _people(frames)
    assert not any(seen[:onset]) and any(seen[onset:])


def test_person_disappears_from_view_and_the_scene_graph(smoke, manifest):
    row = row_of(manifest, "person_disappears")
    frames = read_sidecar(smoke / row["scene_graph_clean"])
    onset = int(round(float(row["anomaly_onset_s"]) * 15))
    has_person = [any(t[0] == "person" for t in f["triplets"]) for f in frames]
    assert all(has_person[onset - 15:onset])
    assert not any(has_person[-30:])  # gone for the last 2 s
    assert episode_info(smoke, row)["cup_final"][2] > TABLE_TOP + 0.2  # the robot still holds the cup


def test_normal_twin_runs_the_whole_script():
    """The same trial as a failure, without it: both grasps hold, no onset, full length."""
    spec = with_anomaly(plan_episodes("smoke", 0)[1], None)  # the failed-grasp trial
    rec = simulate(spec, lambda rgb: None)
    assert [g["ok"] for g in rec.info["grasps"]] == [True, True]
    assert rec.anomaly_onset_t is None and not rec.truncated and not any(rec.anomalous)
    assert rec.frame_t[-1] > rec.info["planned_end_s"] - 0.1


def _p5(trial: int):
    """P5's normal default-profile trial, its frames small (they do not change the physics)."""
    import dataclasses
    spec = [s for s in plan_episodes("default", 0) if s.participant.pid == "P5" and s.anomaly is None][trial]
    return dataclasses.replace(spec, width=96, height=72)


def test_a_far_handover_is_moved_within_reach_and_the_arm_stays_inside_its_joint_limits():
    """P5 hands over further out than the arm reaches inside its limits (a real Panda stops at them). The handover
    point moves towards the robot until it is reachable, and the trial runs its whole script with every joint
    inside its limits and no torque near saturation."""
    from madri_core.sim.world import JOINT_LOWER, JOINT_UPPER, MAX_TORQUE
    lo, hi = np.array(JOINT_LOWER), np.array(JOINT_UPPER)
    rec = simulate(_p5(0), lambda rgb: None)
    q, tau = np.asarray(rec.q), np.asarray(rec.tau)
    assert ((q >= lo) & (q <= hi)).all() and np.abs(tau[:, 3]).max() < 0.5 * MAX_TORQUE[3]
    assert [g["ok"] for g in rec.info["grasps"]] == [True, True] and rec.anomaly_onset_t is None
    assert rec.frame_t[-1] > rec.info["planned_end_s"] - 0.1 and 0 < max(rec.info["handover_moved_in_m"]) < 0.1


def test_a_handover_point_within_reach_is_left_where_it_is():
    from madri_core.sim.episode import Episode
    ep = Episode(_p5(1))
    try:
        assert ep.rec.info["handover_moved_in_m"] == [0.0, 0.0]
    finally:
        ep.world.close()


def test_the_joint_limit_margin_and_the_speed_share_must_be_positive():
    """Both hold the arm to what a Panda can do; there is no setting that turns them off."""
    import dataclasses
    from madri_core.sim.config import SceneConfig
    for field, bad in (("joint_limit_margin", 0.0), ("joint_limit_margin", 0.4), ("joint_speed_limit", 0.0),
                       ("joint_speed_limit", 1.5)):
        with pytest.raises(ValueError, match=field):
            dataclasses.replace(SceneConfig(), **{field: bad}).validate()


def test_the_arm_goes_home_in_joint_space_from_a_far_hand_back_inside_its_limits():
    """P9 (study profile) takes the cup back far out; a move home solved by inverse kinematics from there can follow
    a branch with the elbow stretched against joint 4's limit and stop short. The arm goes home in joint space: it
    ends where it started, every joint inside its limits."""
    import dataclasses
    from madri_core.sim.episode import Episode
    from madri_core.sim.recording import joint_limit_excursion
    spec = next(s for s in plan_episodes("study", 0) if s.episode == "p9_t04")
    assert spec.anomaly is None and spec.scene.joint_limit_margin == 0.05
    spec = dataclasses.replace(spec, width=96, height=72)
    rec = simulate(spec, lambda rgb: None)
    assert rec.info["joint_limit_excursion_rad"] == joint_limit_excursion(rec.q).round(4).tolist()
    assert max(rec.info["joint_limit_excursion_rad"]) == 0.0
    ep = Episode(spec)
    try:
        assert np.linalg.norm(np.asarray(rec.info["grasp_point_final"]) - ep.home) < 0.01
    finally:
        ep.world.close()


def test_a_handover_the_warm_started_ik_would_miss_is_solved_from_home_and_grasped():
    """P5 (default profile) hands over far out: in `p5_t12`, a normal recording, a solution warm-started from the last
    command leaves the narrowed limits and is solved again from home (counted in `ik_from_home`, or the speed
    limiter engages); both grasps hold, no joint passes a limit, and the speed limits hold the command where the plan
    asks for more."""
    import dataclasses
    spec = next(s for s in plan_episodes("default", 0) if s.episode == "p5_t12")
    assert spec.anomaly is None and spec.scene.joint_limit_margin == 0.05
    rec = simulate(dataclasses.replace(spec, width=96, height=72), lambda rgb: None)
    assert [g["ok"] for g in rec.info["grasps"]] == [True, True]  # the handover, and the pick from the box
    assert max(rec.info["joint_limit_excursion_rad"]) == 0.0
    assert rec.info["speed_limited_updates"] > 0 and max(rec.info["joint_speed_ratio"]) <= 1.0


def test_the_ik_solved_from_a_given_posture_converges_and_leaves_the_arm_as_it_was():
    """The solve from the home posture (and the warm start from the last command) sets the arm there for the solve
    (PyBullet's `currentPositions` seeds only the first iteration and does not converge): it reaches the point, and
    the simulation's arm state, velocities included, is as before."""
    import pybullet as pb
    from madri_core.sim.episode import Episode
    from madri_core.sim.world import ARM_JOINTS, HOME
    ep = Episode(_p5(0))
    try:
        ep.world.settle_arm(ep._ik(ep.home), 0.03, 1.0)
        r, c = ep.world.robot, ep.c
        for j in ARM_JOINTS:  # a moving arm away from home
            pb.resetJointState(r, j, HOME[j] + 0.1, 0.2 * (j + 1), physicsClientId=c)
        before = [pb.getJointState(r, j, physicsClientId=c)[:2] for j in ARM_JOINTS]
        goal = ep.home + np.array([0.05, -0.2, -0.1])
        q = ep.arm.solve(goal, HOME, 500)
        after = [pb.getJointState(r, j, physicsClientId=c)[:2] for j in ARM_JOINTS]
        np.testing.assert_allclose(np.array(after), np.array(before), atol=1e-9)
        assert np.linalg.norm(ep.arm.grasp_point(q) - goal) < 1e-3
    finally:
        ep.world.close()


def test_a_far_handover_stays_within_the_joint_speed_limits_and_a_lower_share_holds_the_arm_to_it():
    """P5 hands over far out, near the stretched elbow, where the inverse kinematics asks joint 4 for more than a Panda
    can (a real Panda stops with joint_velocity_violation). The command is held within 0.95 of the limits: the move
    runs late, catches up, and the trial runs its whole script, both grasps holding. At half the limits the limiter,
    not the plan, bounds the speed."""
    import dataclasses
    assert plan_episodes("default", 0)[0].scene.joint_speed_limit == 0.95
    rec = simulate(_p5(0), lambda rgb: None)
    assert max(rec.info["joint_speed_ratio"]) <= 1.0
    assert [g["ok"] for g in rec.info["grasps"]] == [True, True] and rec.anomaly_onset_t is None
    assert rec.frame_t[-1] > rec.info["planned_end_s"] - 0.1 and max(rec.info["joint_limit_excursion_rad"]) == 0.0
    half = _p5(0)
    half = dataclasses.replace(half, scene=dataclasses.replace(half.scene, joint_speed_limit=0.5))
    slow = simulate(half, lambda rgb: None)
    assert max(slow.info["joint_speed_ratio"]) < 0.6 and slow.info["speed_limited_updates"] > 0  # the arm's tracking
    # overshoots its command by up to 12 % here; unlimited, this trial reaches 0.955
