"""The clip table on the smoke dataset and on a damaged copy of it: labels, blocks, exclusions and
errors naming the files, the cache, and `python -m madri_core prepare`."""
import json
import shutil
import subprocess
import sys

import numpy as np
import pandas as pd
import pytest

from madri_core import params as P
from madri_core.ingest import table as tables
from madri_core.ingest.graphs import OED, frame_matrices, graph_block
from madri_core.vocab import ACTIONS, AG_OBJECTS, AG_PREDICATES

from .bags import write_bag
from .videos import write_video

PARAMS = P.load("smoke.yaml")
CLI = [sys.executable, "-m", "madri_core"]


def test_table_of_the_smoke_dataset(smoke, manifest):
    t = tables.load(smoke, PARAMS, progress=False)
    c = t.clips
    assert set(c.episode) == set(manifest.episode)
    assert t.blocks["sensor"].shape == (len(c), 72) and t.blocks["scene_graph"].shape == (len(c), 37 * 26)
    assert t.blocks["frames"].shape == (len(c), 32)
    # after the joint fault's safety stop the video goes on and the arm's topics stop: those clips, and only
    # those, are sensor-missing (a note, not an exclusion: vision-only runs keep them)
    jf = manifest[manifest.anomaly_type == "joint_fault"].iloc[0]
    end = json.loads((smoke / jf["video"]).with_name("info.json").read_text())["sensor_end_s"]
    gone = (c.episode == jf.episode) & (c.end_s > end + PARAMS["sensor_max_gap_s"])
    assert gone.sum() >= 2 and (~c.sensor_ok[gone]).all() and c.sensor_ok[~gone].all()
    assert np.isfinite(t.blocks["sensor"][~gone.to_numpy()]).all() and np.isnan(t.blocks["sensor"][gone.to_numpy()]).any(1).all()
    assert list(t.issues.episode) == [jf.episode] and (t.issues.kind == "note").all()
    # the torques and the arm's motion on the clip's grid: 7 torques; 7 positions, 7 velocities, 2 fingers and
    # their rates; missing where the arm stopped, as the sensor block, and in a padded final clip too short to hold
    # two samples (only samples inside the window count)
    n = PARAMS["motion_points"]
    assert t.blocks["effort"].shape == (len(c), n * 7) and t.blocks["motion"].shape == (len(c), n * 2 * 16)
    ok = ~gone.to_numpy() & (c.end_s - c.start_s > 0.2).to_numpy()
    for b in ("effort", "motion"):
        assert np.isfinite(t.blocks[b][ok]).all() and np.isnan(t.blocks[b][gone.to_numpy()]).any(1).all()
    M = t.blocks["motion"].reshape(len(c), n, 32)  # positions 0-6, velocities 7-13, their rates 16-22, 23-29
    dt = (c.end_s - c.start_s).to_numpy()[:, None] / n
    assert np.corrcoef(M[ok, :, 16:23].ravel(), M[ok, :, 7:14].ravel())[0, 1] > 0.95  # a position's rate is its velocity
    assert np.median(np.abs(np.diff(M[ok, :, 0:7], axis=1) / dt[ok, :, None] - M[ok, 1:, 7:14])) < 0.05
    # the watchdog's view: after the stop the arm's gap grows past anything a normal clip shows; the video and
    # the scene graph keep publishing
    gaps = t.blocks["silence"]
    assert gaps.shape == (len(c), 2 + len(PARAMS["sensor_channels"])) and np.isfinite(gaps).all()
    normal = (c.anomaly_type == "").to_numpy()
    after = gone.to_numpy()
    assert gaps[after, 1].min() > 2 * gaps[normal, 1].max() and gaps[after, 1].min() > 0.5
    assert gaps[after, 0].max() <= gaps[normal, 0].max() + 1e-6 and gaps[after, -1].max() <= gaps[normal, -1].max() + 1e-6
    for ep, g in c.groupby("episode"):
        row = manifest[manifest.episode == ep].iloc[0]
        lab = pd.read_csv(smoke / row["labels"], keep_default_na=False)
        first = g.iloc[0]
        counts = lab.iloc[:32].action.value_counts()
        assert first.action == counts.index[0]  # the majority of the clip's frames
        share = t.blocks["actions"][g.index[0]]  # the soft label: each action's share of the frames
        np.testing.assert_allclose(share, [counts.get(a, 0) / 32 for a in ACTIONS], atol=1e-6)
        assert np.allclose(np.diff(g.start_s), 32 / 15)
        assert first.t0_clock == pytest.approx(float(row["video_start_s"]))
        # an anomalous clip holds an anomalous frame; a clip before the onset holds none
        for r in g.itertuples():
            f = lab[(lab.t_s >= r.start_s - 1e-6) & (lab.t_s < r.end_s - 1e-6)]
            assert r.anomaly == bool(f.anomaly.any())
    assert set(c.action) <= set(ACTIONS) and c.anomaly.any() and (~c.anomaly).any()
    # the noisy graph differs from the clean one, both in vocabulary
    assert (t.blocks["scene_graph"] != t.blocks["scene_graph_clean"]).any()


def test_partial_clips_are_padded_when_asked(smoke):
    drop = tables.build(smoke, {**PARAMS, "partial_clip": "drop"}, progress=False)
    pad = tables.build(smoke, {**PARAMS, "partial_clip": "pad"}, progress=False)
    assert len(pad) > len(drop)
    last = pad.clips.groupby("episode").tail(1)
    assert (last.real_frames <= 32).all() and (last.real_frames < 32).any()
    jf = pad.clips[pad.clips.anomaly_type == "joint_fault"]
    assert jf.anomaly.any()  # the fault sits in the short final clip of its truncated recording


@pytest.fixture(scope="module")
def damaged(smoke, tmp_path_factory):
    """A copy of the smoke dataset with one problem per recording."""
    root = tmp_path_factory.mktemp("damaged") / "ds"
    shutil.copytree(smoke, root)
    m = pd.read_csv(root / "manifest.csv", keep_default_na=False, dtype=str)
    eps = list(m.episode)
    m.loc[0, "bag"] = ""  # no bag
    m.loc[1, "bag"] = m.loc[3, "bag"]  # the bag of another recording (an hour later)
    (root / m.loc[2, "video"]).write_bytes((root / m.loc[2, "video"]).read_bytes()[:3000])  # truncated video
    write_video(root / "short.mp4", np.arange(20) / 15)  # shorter than one clip
    m.loc[4, "video"] = "short.mp4"
    # NaN torques in recording 5: rewrite its bag with a stretch of NaN
    from madri_core.ingest.contract import ARM_TOPIC, GRIPPER_TOPIC

    from .bags import read_field as read_joint_states
    bag = root / m.loc[5, "bag"]
    t, tau = read_joint_states(bag, ARM_TOPIC, "effort")
    tg, fing = read_joint_states(bag, GRIPPER_TOPIC, "position")
    tau[(t > t[0] + 3.0) & (t < t[0] + 5.0)] = np.nan
    shutil.rmtree(bag)
    write_bag(bag, {ARM_TOPIC: ("joint_state", t, tau, "effort"), GRIPPER_TOPIC: ("joint_state", tg, fing, "position")})
    m.to_csv(root / "manifest.csv", index=False)
    return root, eps


def test_each_bad_input_is_an_error_naming_the_file_or_a_recorded_exclusion(damaged):
    root, eps = damaged
    t = tables.build(root, {**PARAMS, "partial_clip": "drop"}, progress=False)
    iss = t.issues.set_index("episode")
    assert iss.loc[eps[0], "kind"] == "exclusion" and "no bag" in iss.loc[eps[0], "reason"]
    assert not t.clips[t.clips.episode == eps[0]].sensor_ok.any()
    assert np.isnan(t.blocks["sensor"][(t.clips.episode == eps[0]).to_numpy()]).all()  # missing, not zero
    r1 = iss.loc[eps[1]]
    assert r1.kind == "error" and eps[3] in r1.reason and eps[1] in r1.reason and "does not overlap" in r1.reason
    r2 = iss.loc[eps[2]]
    assert r2.kind == "error" and "video.mp4" in r2.reason and eps[2] not in set(t.clips.episode)
    r4 = iss.loc[eps[4]]
    assert r4.kind == "exclusion" and "short.mp4" in r4.reason and "shorter than one clip" in r4.reason
    c5 = t.clips.episode == eps[5]
    s5 = t.blocks["sensor"][c5.to_numpy()]
    assert not t.clips[c5].sensor_ok.all() and t.clips[c5].sensor_ok.any()
    assert np.isnan(s5).any() and not (s5 == 0).all(axis=1).any()  # NaN bins, never zeros
    assert "no sample" in iss.loc[eps[5], "reason"]


def test_prepare_reports_per_recording_and_exits_1_on_a_broken_input(damaged, smoke, tmp_path):
    root, eps = damaged
    r = subprocess.run(CLI + ["prepare", "--data", str(root), "--params", "smoke.yaml", "--quiet"],
                       capture_output=True, text=True)
    assert r.returncode == 1, r.stderr
    assert eps[1] in r.stdout and "does not overlap" in r.stdout and "2 error(s)" in r.stdout
    out = tmp_path / "clips.parquet"
    r = subprocess.run(CLI + ["prepare", "--data", str(smoke), "--params", "smoke.yaml", "--out", str(out), "--quiet"],
                       capture_output=True, text=True)
    assert r.returncode == 0, r.stderr
    df = pd.read_parquet(out)
    assert len(df) > 0 and len(df.sensor.iloc[0]) == 72 and "0 error(s)" in r.stdout
    r = subprocess.run(CLI + ["prepare", "--data", str(tmp_path), "--params", "smoke.yaml"], capture_output=True, text=True)
    assert r.returncode == 2 and "manifest.csv" in r.stderr


def test_cache_is_reused_and_rebuilt_on_a_changed_input_or_parameter(smoke, tmp_path, monkeypatch):
    root = tmp_path / "ds"
    shutil.copytree(smoke, root)
    built = []
    real = tables.build
    monkeypatch.setattr(tables, "build", lambda *a, **k: built.append(1) or real(*a, **k))
    a = tables.load(root, PARAMS, progress=False)
    b = tables.load(root, PARAMS, progress=False)
    assert len(built) == 1 and a.key == b.key
    pd.testing.assert_frame_equal(a.clips, b.clips)
    tables.load(root, {**PARAMS, "sensor_bins": 4}, progress=False)
    assert len(built) == 2
    lab = root / "episodes" / a.clips.episode.iloc[0] / "labels.csv"
    lab.write_text(lab.read_text())  # same content, new mtime
    tables.load(root, PARAMS, progress=False)
    assert len(built) == 3


def test_an_interrupted_cache_write_leaves_no_cache(smoke, tmp_path, monkeypatch):
    root = tmp_path / "ds"
    shutil.copytree(smoke, root)

    def boom(*a, **k):
        raise KeyboardInterrupt
    monkeypatch.setattr(tables.np, "savez", boom)
    with pytest.raises(KeyboardInterrupt):
        tables.load(root, PARAMS, progress=False)
    monkeypatch.undo()
    key = tables.cache_key(root, PARAMS)
    from madri_core import paths
    assert not (paths.cache_dir("clip_table") / key).exists()
    built = []
    real = tables.build
    monkeypatch.setattr(tables, "build", lambda *a, **k: built.append(1) or real(*a, **k))
    tables.load(root, PARAMS, progress=False)
    assert built == [1]


def test_oed_predictions_give_score_times_predicate(tmp_path):
    att, spa, con = [0.7, 0.2, 0.1], [0.0] * 6, [0.0] * 17
    spa[2] = 0.5  # in_front_of
    con[5] = 0.9  # holding
    doc = {"format": OED, "fps": 15, "frames": [
        {"frame": 0, "t_s": 0.0, "objects": [{"class": "cup/glass/bottle", "score": 0.8, "attention": att,
                                               "spatial": spa, "contacting": con}]},
        {"frame": 1, "t_s": 1 / 15, "objects": [{"class": 11, "score": 0.5, "attention": [0.9, 0.05, 0.05],
                                                  "spatial": [0.0] * 6, "contacting": [0.0] * 17}]},
        {"frame": 2, "t_s": 5.0, "objects": [{"class": "table", "score": 1.0, "attention": [1, 0, 0],
                                               "spatial": [0] * 6, "contacting": [0] * 17}]}]}
    path = tmp_path / "oed.json"
    path.write_text(json.dumps(doc))
    t, m = frame_matrices(path)
    blk, ok = graph_block(t, m, 0.0, 2.0)
    blk = blk.reshape(37, 26)
    cup, table = AG_OBJECTS.index("cup/glass/bottle"), AG_OBJECTS.index("table")
    assert ok and blk[cup, AG_PREDICATES.index("looking_at")] == pytest.approx(max(0.8 * 0.7, 0.5 * 0.9))
    assert blk[cup, AG_PREDICATES.index("holding")] == pytest.approx(0.72)
    assert blk[cup, AG_PREDICATES.index("in_front_of")] == pytest.approx(0.4)
    assert blk[table].max() == 0  # frame 2 lies outside the clip
    blk, ok = graph_block(t, m, 10.0, 12.0)
    assert not ok and np.isnan(blk).all()
    doc["frames"][0]["objects"][0]["spatial"] = [0.1]
    path.write_text(json.dumps(doc))
    with pytest.raises(ValueError, match="oed.json.*spatial has 1 scores"):
        frame_matrices(path)


def test_a_manifest_naming_files_outside_its_folder_is_refused_unless_allowed(tmp_path, monkeypatch):
    from madri_core.ingest.table import ALLOW_OUTSIDE, read_manifest
    root = tmp_path / "ds"
    root.mkdir()
    row = {"episode": "e1", "participant": "P1", "video": "episodes/e1/video.mp4", "video_start_s": "0",
           "labels": "episodes/e1/labels.csv", "bag": ""}
    for col, bad in (("video", "../elsewhere/video.mp4"), ("bag", "/etc"), ("labels", "episodes/../../x.csv")):
        pd.DataFrame([{**row, col: bad}]).to_csv(root / "manifest.csv", index=False)
        with pytest.raises(ValueError, match=rf"manifest.csv: episode 'e1': {col} .* leaves the dataset folder"):
            read_manifest(root)
    pd.DataFrame([row]).to_csv(root / "manifest.csv", index=False)
    assert read_manifest(root).bag.iloc[0] == ""  # an empty optional path stays empty (never the folder itself)
    pd.DataFrame([{**row, "video": "../elsewhere/video.mp4"}]).to_csv(root / "manifest.csv", index=False)
    monkeypatch.setenv(ALLOW_OUTSIDE, "1")
    assert read_manifest(root).video.iloc[0] == "../elsewhere/video.mp4"
