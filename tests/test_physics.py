"""Each failure has the signature its physics gives it."""
import numpy as np
import pandas as pd
import pytest

from madri_core.ingest.contract import ARM_TOPIC, GRIPPER_TOPIC
from madri_core.sim.episode import simulate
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
    """Against its twin — the same episode and seed with the lamp out of the way — the torques are the
    same until the arm touches the lamp, then jump."""
    row = row_of(manifest, "collision")
    spec = next(s for s in plan_episodes("smoke", 0) if s.episode == row["episode"])
    twin = simulate(with_anomaly(spec, None), lambda rgb: None)
    t, tau = read_joint_states(smoke / row["bag"], ARM_TOPIC, "effort")
    t = t - float(row["video_start_s"])
    n = min(len(t), len(twin.tau))
    diff = np.abs(tau[:n] - np.asarray(twin.tau)[:n]).max(1)
    onset = float(row["anomaly_onset_s"])
    assert diff[t[:n] < onset - 0.1].max() < 0.5
    assert diff[(t[:n] >= onset - 0.05)].max() > 10.0  # Nm


def test_joint_fault_stops_the_robot_and_ends_the_recording_early(smoke, manifest):
    row = row_of(manifest, "joint_fault")
    info = episode_info(smoke, row)
    assert info["truncated"]
    assert float(row["duration_s"]) < info["planned_end_s"] - 2.0
    assert 0 < info["reflex_s"] - info["anomaly_onset_s"] < 1.0
    t, q = read_joint_states(smoke / row["bag"], ARM_TOPIC, "position")
    _, tau = read_joint_states(smoke / row["bag"], ARM_TOPIC, "effort")
    t = t - float(row["video_start_s"])
    j = info["fault_joint"] - 1
    after = t > info["reflex_s"] + 0.3
    assert np.abs(np.diff(q[after], axis=0)).max() < 1e-3  # braked: the arm stands still
    # the faulty joint's motor torque collapses between the fault and the brakes
    window = (t > info["anomaly_onset_s"] + 0.01) & (t < info["reflex_s"])
    assert window.any() and np.abs(tau[window, j]).max() <= 0.06 * (87 if j < 4 else 12)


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
