"""The files a simulated dataset is made of read back as real recordings would."""
import json
from pathlib import Path

import numpy as np
import pandas as pd
import pytest
from rosbags.highlevel import AnyReader

from madri_core.ingest.clips import frame_times
from madri_core.ingest.contract import ARM_TOPIC, FRANKA_STATE_TOPIC, GRIPPER_TOPIC, JOINT_STATE, MANIFEST_COLUMNS, bag_path
from madri_core.ingest.graphs import frame_matrices, graph_block
from madri_core.sim.dataset import Options, generate_episode
from madri_core.sim.participants import PROFILES, plan_episodes
from madri_core.vocab import ACTIONS, AG_OBJECTS, AG_PREDICATES, ANOMALY_KINDS

from .bags import read_field as read_joint_states
from .bags import sidecar_frames as read_sidecar
from .conftest import episode_info


def test_manifest_layout(smoke, manifest):
    assert tuple(manifest.columns) == MANIFEST_COLUMNS
    cfg = PROFILES["smoke"]
    assert len(manifest) == cfg["participants"] * cfg["trials"]
    assert (manifest.anomaly_type != "").sum() == cfg["failures"]
    kinds = set(manifest["anomaly_type"]) - {""}
    assert kinds == set(ANOMALY_KINDS)  # the smoke profile covers every failure kind
    for _, row in manifest.iterrows():
        for col in ("video", "bag", "scene_graph", "labels", "scene_graph_clean"):
            assert (smoke / row[col]).exists(), row[col]
        assert (row["anomaly_onset_s"] == "") == (row["anomaly_type"] == "")
    assert not smoke.with_name(smoke.name + ".partial").exists()


def test_videos_decode_at_15_fps_with_manifest_duration(smoke, manifest):
    for _, row in manifest.iterrows():
        times = frame_times(smoke / row["video"])
        assert np.allclose(np.diff(times), 1 / 15, atol=1e-3)
        assert len(times) / 15 == pytest.approx(float(row["duration_s"]), abs=1e-6)
        labels = pd.read_csv(smoke / row["labels"], keep_default_na=False)
        assert len(labels) == len(times)


def _check_bag(path: Path, video_start: float, duration: float, sensor_end: float):
    """The arm on JointState and on franka_msgs/FrankaState (its full real definition), the gripper on JointState;
    franka_ros publishes the measured torque tau_J as the JointState effort."""
    with AnyReader([path]) as reader:
        topics = {c.topic: c.msgtype for c in reader.connections}
        definition = next(c.msgdef for c in reader.connections if c.topic == FRANKA_STATE_TOPIC)
    assert topics == {ARM_TOPIC: JOINT_STATE, GRIPPER_TOPIC: JOINT_STATE, FRANKA_STATE_TOPIC: "franka_msgs/msg/FrankaState"}
    assert all(f in definition.data for f in ("float64[7] tau_J", "float64[6] O_F_ext_hat_K", "uint8 robot_mode",
                                              "float64[16] O_T_EE", "bool joint_reflex"))
    t, tau = read_joint_states(path, ARM_TOPIC, "effort")
    tf, tau_j = read_joint_states(path, FRANKA_STATE_TOPIC, "tau_J")
    _, q = read_joint_states(path, FRANKA_STATE_TOPIC, "q")
    _, q_js = read_joint_states(path, ARM_TOPIC, "position")
    assert np.array_equal(t, tf) and np.array_equal(tau, tau_j) and np.array_equal(q, q_js)
    tg, fingers = read_joint_states(path, GRIPPER_TOPIC, "position")
    assert tau.shape[1] == 7 and fingers.shape[1] == 2
    assert np.allclose(t, tg)
    assert np.median(np.diff(t)) == pytest.approx(1 / 30, rel=1e-3)
    assert t.min() >= video_start - 1e-6 and t.max() < video_start + duration
    assert len(t) == pytest.approx(sensor_end * 30, abs=2)
    assert np.all(np.isfinite(tau)) and np.all((fingers >= -1e-3) & (fingers <= 0.045))


def test_ros2_bags_read_back(smoke, manifest):
    for _, row in manifest.iterrows():
        assert (smoke / row["bag"]).is_dir() and list((smoke / row["bag"]).glob("*.db3"))
        info = episode_info(smoke, row)
        _check_bag(smoke / row["bag"], float(row["video_start_s"]), float(row["duration_s"]), info["sensor_end_s"])


def test_ros1_bag_reads_back(tmp_path):
    spec = plan_episodes("smoke", 0)[1]  # the shortest smoke episode
    row = generate_episode(spec, tmp_path / spec.episode, Options(profile="smoke", bag_format="ros1"), 1_800_000_000)
    bag = tmp_path / Path(row["bag"]).relative_to("episodes")
    assert bag.suffix == ".bag" and bag.is_file()
    assert bag == bag_path(tmp_path / spec.episode, "ros1")
    info = json.loads((tmp_path / spec.episode / "info.json").read_text())
    _check_bag(bag, float(row["video_start_s"]), float(row["duration_s"]), info["sensor_end_s"])


def test_labels_cover_the_paper_classes(smoke, manifest):
    normal = manifest[manifest["anomaly_type"] == ""]
    for _, row in normal.iterrows():
        lab = pd.read_csv(smoke / row["labels"], keep_default_na=False)
        assert set(lab["action"]) == set(ACTIONS)
        assert lab["anomaly"].sum() == 0 and (lab["anomaly_type"] == "").all()
    for _, row in manifest[manifest["anomaly_type"] != ""].iterrows():
        lab = pd.read_csv(smoke / row["labels"], keep_default_na=False)
        assert set(lab["action"]) <= set(ACTIONS)
        onset = float(row["anomaly_onset_s"])
        after = lab["t_s"] >= onset - 1e-6
        assert (lab.loc[after, "anomaly"] == 1).all() and (lab.loc[~after, "anomaly"] == 0).all()
        assert (lab.loc[after, "anomaly_type"] == row["anomaly_type"]).all()


def test_scene_graphs_clean_and_noisy(smoke, manifest):
    row = manifest.iloc[0]
    clean = read_sidecar(smoke / row["scene_graph_clean"])
    noisy = read_sidecar(smoke / row["scene_graph"])
    n = int(round(float(row["duration_s"]) * 15))
    assert len(clean) == len(noisy) == n
    vocab_o, vocab_p = set(AG_OBJECTS) | {"robot", "person"}, set(AG_PREDICATES)
    for f in clean + noisy:
        for s, p, o, score in f["triplets"]:
            assert p in vocab_p and o in vocab_o and 0 < score <= 1
    assert all(sc == 1.0 for f in clean for *_, sc in f["triplets"])
    # the noise model misses true relations and invents false ones
    true = {tuple(t[:3]) for f in clean for t in f["triplets"]}
    seen = {tuple(t[:3]) for f in noisy for t in f["triplets"]}
    assert seen - true and sum(len(f["triplets"]) for f in noisy) != sum(len(f["triplets"]) for f in clean)
    t, mats = frame_matrices(smoke / row["scene_graph_clean"])  # what the pipeline reads: the person's relations
    m, ok = graph_block(t, mats, 32 / 15, 64 / 15)
    m = m.reshape(len(AG_OBJECTS), len(AG_PREDICATES))
    assert ok and m.shape == (37, 26) and m[AG_OBJECTS.index("table")].max() == 1.0
    # the person walks in from out of view holding the cup
    assert not any(t[0] == "person" for t in clean[0]["triplets"])
    first = next(f for f in clean if any(t[0] == "person" and t[2] == "cup/glass/bottle" for t in f["triplets"]))
    assert ("person", "holding", "cup/glass/bottle", 1.0) in [tuple(t) for t in first["triplets"]]


def test_torques_look_like_a_real_panda(smoke, manifest):
    """Ranges of a real Panda's normal run (the MADRI authors' public release, CITATION.cff), with room for other motions."""
    for _, row in manifest[manifest["anomaly_type"] == ""].iterrows():
        _, tau = read_joint_states(smoke / row["bag"], ARM_TOPIC, "effort")
        assert -50 < tau[:, 1].mean() < -10  # joint 2 carries the arm: real mean -39 Nm
        assert 10 < tau[:, 3].mean() < 30  # joint 4: real mean 22.8 Nm
        assert np.abs(tau[:, 4:]).max() <= 12.5  # wrist joints stay under their 12 Nm limit (+ sensor noise)
        assert tau.std(0).min() > 0.01  # every joint's torque moves: physics, not a constant
        info = episode_info(smoke, row)
        assert info["sensor_samples"] == len(tau)
