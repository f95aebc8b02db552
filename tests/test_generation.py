"""Determinism, the CLI, atomic and resumable generation, the overview notebook."""
import filecmp
import json
import subprocess
import sys
from collections import Counter

import numpy as np
import pytest

from madri_core import paths
from madri_core.ingest.contract import ARM_TOPIC, FRANKA_STATE_TOPIC, GRIPPER_TOPIC
from madri_core.sim.dataset import CLOCK_ORIGIN_S, Options, generate_episode
from madri_core.sim.participants import PROFILES, plan_episodes
from madri_core.vocab import ANOMALY_KINDS

from .bags import read_field as read_joint_states

CLI = [sys.executable, "-m", "madri_core"]


def test_plan_is_deterministic_and_spreads_failures():
    a, b = plan_episodes("default", 7), plan_episodes("default", 7)
    assert a == b and plan_episodes("default", 8) != a
    assert len(a) == 72 and sum(s.anomaly is not None for s in a) == 21
    per = {}
    for s in a:
        per.setdefault(s.participant.pid, 0)
        per[s.participant.pid] += s.anomaly is not None
    assert len(per) == 6 and min(per.values()) >= 3  # every held-out participant has failures
    kinds = Counter(s.anomaly for s in a if s.anomaly)
    assert set(kinds) == set(ANOMALY_KINDS) and set(kinds.values()) == {3}


def test_the_holdout_profile_records_the_test_participants_anew():
    """Live monitoring's confirmation set: new recordings of the default's test participants P4-P6 only, every
    failure kind twice, more than 30 minutes' worth of normal video (recordings are 17-18 s before an onset on
    average), and not one episode
    seed shared with the default dataset of the same seed (its own random stream)."""
    specs = plan_episodes("holdout", 0)
    assert len(specs) == 120 and {s.participant.pid for s in specs} == {"P4", "P5", "P6"}
    assert set(Counter(s.anomaly for s in specs if s.anomaly).values()) == {2}
    assert len(set(Counter(s.anomaly for s in specs if s.anomaly))) == len(ANOMALY_KINDS)
    assert sum(s.anomaly is None for s in specs) == 106
    assert all(s.trial > 1 for s in specs if s.anomaly)
    default = plan_episodes("default", 0)
    assert not {s.seed for s in specs} & {s.seed for s in default} and len({s.seed for s in specs}) == 120
    # the other profiles draw as before the holdout's own stream existed
    assert [s.seed for s in default] == [int(c.generate_state(1)[0]) for c in np.random.SeedSequence(0).spawn(72)]


def test_the_long_confirmation_profile_has_twice_the_normal_recordings_and_no_episode_of_the_short_one():
    """The detectors' long confirmation set: P4-P6 anew, 6 failures of each kind, 198 normal recordings (the
    `confirm` profile: 102), none of its episode seeds shared with the `confirm` or `default` sets of that seed."""
    specs = plan_episodes("confirm_long", 8)
    assert len(specs) == 240 and {s.participant.pid for s in specs} == {"P4", "P5", "P6"}
    kinds = Counter(s.anomaly for s in specs if s.anomaly)
    assert set(kinds) == set(ANOMALY_KINDS) and set(kinds.values()) == {6}
    assert sum(s.anomaly is None for s in specs) == 198
    assert set(Counter(s.participant.pid for s in specs if s.anomaly).values()) == {14}
    others = {s.seed for p in ("confirm", "default") for s in plan_episodes(p, 8)}
    assert len({s.seed for s in specs}) == 240 and not {s.seed for s in specs} & others


def test_the_development_profile_holds_only_people_the_default_split_never_trains_nor_tests_on():
    """`dev_people`: P7-P10 (never a training, validation or test participant of the default split), every
    failure kind 4 times, no episode seed shared with the default or study sets of that seed."""
    from madri_core import params as P
    specs = plan_episodes("dev_people", 0)
    people = {s.participant.pid for s in specs}
    p = P.load("default.yaml")
    assert people == {"P7", "P8", "P9", "P10"} and len(specs) == 120
    assert not people & set(p["train_participants"] + p["val_participants"] + p["test_participants"])
    kinds = Counter(s.anomaly for s in specs if s.anomaly)
    assert set(kinds) == set(ANOMALY_KINDS) and set(kinds.values()) == {4}
    assert set(Counter(s.participant.pid for s in specs if s.anomaly).values()) == {7}
    assert all(s.trial > 1 for s in specs if s.anomaly)
    others = {s.seed for q in ("default", "study") for s in plan_episodes(q, 0)}
    assert len({s.seed for s in specs}) == 120 and not {s.seed for s in specs} & others


def test_the_unseen_calibration_profile_is_normal_recordings_of_people_outside_the_default_split():
    """`calibration_unseen`: 120 normal recordings of P7-P10, none sharing an episode seed with the development
    set of those people or the confirmation set of that seed."""
    specs = plan_episodes("calibration_unseen", 0)
    assert len(specs) == 120 and {s.participant.pid for s in specs} == {"P7", "P8", "P9", "P10"}
    assert all(s.anomaly is None for s in specs)
    others = {s.seed for q in ("dev_people", "confirm_long", "study") for s in plan_episodes(q, 0)}
    assert len({s.seed for s in specs}) == 120 and not {s.seed for s in specs} & others


@pytest.mark.parametrize("seed", [0, 1, 2])
def test_study_profile_has_enough_failures_of_every_kind_for_every_participant(seed):
    specs = plan_episodes("study", seed)
    assert len(specs) == 120 and len({s.participant.pid for s in specs}) == 10
    kinds = Counter(s.anomaly for s in specs if s.anomaly)
    assert set(kinds) == set(ANOMALY_KINDS) and min(kinds.values()) >= 6
    per = Counter(s.participant.pid for s in specs if s.anomaly)
    assert len(per) == 10 and min(per.values()) >= 3
    assert all(s.trial > 1 for s in specs if s.anomaly)  # every participant's first trial is normal
    assert len({s.seed for s in specs}) == 120


def test_same_seed_gives_identical_videos_labels_bags_and_manifest_row(smoke_generation, manifest, tmp_path):
    """One episode generated on its own equals the session's dataset's: the one its generation's kill caught
    half-written (conftest.py), else the first made after the resume."""
    smoke, state = smoke_generation
    redone = state["half_written"] or sorted(set(manifest.episode) - set(state["done"]))
    i = int(np.flatnonzero(manifest.episode.to_numpy() == redone[0])[0])
    spec = plan_episodes("smoke", 0)[i]
    row = generate_episode(spec, tmp_path / spec.episode, Options(profile="smoke"), CLOCK_ORIGIN_S + 3600 * i)
    assert {k: str(v) for k, v in row.items()} == {k: str(v) for k, v in manifest.iloc[i].to_dict().items()}
    here, there = tmp_path / spec.episode, smoke / "episodes" / spec.episode
    for name in ("video.mp4", "labels.csv", "scene_graph.json", "scene_graph_clean.json", "sim_state.csv"):
        assert filecmp.cmp(here / name, there / name, shallow=False), name
    channels = [(t, f) for t in (ARM_TOPIC, GRIPPER_TOPIC) for f in ("position", "velocity", "effort")]
    for topic, field in channels + [(FRANKA_STATE_TOPIC, f) for f in ("tau_J", "q", "O_F_ext_hat_K")]:
        ta, va = read_joint_states(here / "robot_bag", topic, field)
        tb, vb = read_joint_states(there / "robot_bag", topic, field)
        assert np.array_equal(ta, tb) and np.array_equal(va, vb)
    ia, ib = (json.loads((d / "info.json").read_text()) for d in (here, there))
    ia.pop("generation_s"), ib.pop("generation_s")
    assert ia == ib


def test_the_video_writer_gives_the_same_bytes_for_the_same_frames(tmp_path):
    """x264 on one thread still varies run to run with macroblock-tree rate control; the writer turns it off."""
    from madri_core.sim.writers import VideoWriter
    rng = np.random.default_rng(0)
    base = rng.integers(0, 255, (72, 96, 3), dtype=np.uint8)
    frames = [np.roll(base, (k, 2 * k), axis=(0, 1)) for k in range(40)]  # a texture in motion
    for i in range(4):
        w = VideoWriter(tmp_path / f"{i}.mp4", 15, 96, 72)
        for f in frames:
            w.write(f)
        w.close()
    first = (tmp_path / "0.mp4").read_bytes()
    assert all((tmp_path / f"{i}.mp4").read_bytes() == first for i in range(1, 4))


def test_help_lists_the_subcommands():
    out = subprocess.run(CLI + ["--help"], capture_output=True, text=True, check=True).stdout
    assert "simulate" in out and "overview" in out


@pytest.mark.parametrize("args, message", [
    (["--width", "33"], "--width must be an even number"),
    (["--sg-miss-rate", "1.5"], "sg_miss_rate: is a probability in [0, 1], got 1.5"),
    (["--robot-speed", "9"], "robot_speed: must lie in [0.25, 4], got 9.0"),
    (["--scene", "/nonexistent/lab.yaml"], "/nonexistent/lab.yaml: cannot read the scene file"),
    (["--workers", "0"], "--workers must be >= 1"),
])
def test_invalid_options_fail_before_any_work(tmp_path, args, message):
    out = tmp_path / "d"
    r = subprocess.run(CLI + ["simulate", "--profile", "smoke", "--out", str(out), *args], capture_output=True,
                       text=True)
    assert r.returncode == 2 and message in r.stderr
    assert not out.exists() and not out.with_name("d.partial").exists()


def test_refuses_to_overwrite_without_force(smoke):
    r = subprocess.run(CLI + ["simulate", "--profile", "smoke", "--out", str(smoke)], capture_output=True, text=True)
    assert r.returncode == 2 and "exists; pass --force" in r.stderr


def test_overview_notebook_runs_on_the_smoke_dataset(smoke, tmp_path, monkeypatch):
    import nbformat
    from madri_core.notebook import recorded as read_recorded
    from madri_core.notebook import run_notebook

    monkeypatch.setenv("MADRI_RESULTS", str(tmp_path))
    out = run_notebook("00_simulated_dataset.ipynb", "smoke", {"data_dir": str(smoke)})
    assert out == paths.run_dir("smoke") / "00_simulated_dataset.ipynb"
    nb = nbformat.read(out, as_version=4)
    images = sum("image/png" in o.get("data", {}) for c in nb.cells for o in c.get("outputs", []))
    assert images >= 4  # actions, failures, torques, scene graph
    recorded = read_recorded(paths.recorded("smoke", out.name))  # the JSON the notebook's last cell wrote
    cfg = PROFILES["smoke"]
    assert recorded["episodes"] == cfg["participants"] * cfg["trials"] and recorded["failures"] == cfg["failures"]
    assert recorded["graph_relations_clean"] > 0 and recorded["graph_relations_noisy"] > 0
    assert 0 < recorded["sg_missed_share"] < 0.5  # the generator's persistent misses survive the clip maximum
    from madri_core.sim.config import REAL_TAU_J_NOISE
    np.testing.assert_allclose(recorded["torque_noise_measured"], REAL_TAU_J_NOISE, rtol=0.2)
    assert recorded["normal_past_joint_limits"] == 0  # v0.3 keeps normal work inside the joint limits
    assert recorded["normal_past_speed_limits"] == 0  # v0.4 within the joint speed limits


def test_a_dataset_of_another_simulator_version_is_named_once_with_the_commit_that_makes_it(smoke, tmp_path, capsys):
    """dataset.json records the simulator version and the commit that made it. Reading a dataset of another version
    says so once per process, naming that commit (or, for a dataset from before commits were recorded, the release's
    commit); this checkout's own version says nothing."""
    import re
    import shutil
    from madri_core import __version__
    from madri_core.ingest.table import read_manifest
    from madri_core.sim import releases
    ident = json.loads((smoke / "dataset.json").read_text())
    assert ident["generator"] == __version__ and re.fullmatch(r"[0-9a-f]{12}(\+dirty)?|unknown", ident["commit"])
    releases.note_once.cache_clear()
    old = tmp_path / "old"
    shutil.copytree(smoke, old, ignore=shutil.ignore_patterns("episodes"))

    def note_for(ident, times: int = 1) -> str:
        (old / "dataset.json").write_text(json.dumps(ident))
        releases.note_once.cache_clear()
        for _ in range(times):
            try:
                read_manifest(old)  # its episodes are not there: the manifest's check may refuse it, after the note
            except ValueError:
                pass
        return capsys.readouterr().err

    read_manifest(smoke)
    assert "simulator" not in capsys.readouterr().err
    err = note_for({**ident, "generator": "0.3.1", "commit": None}, times=2)
    assert err.count("was made by simulator v0.3.1") == 1 and str(old.resolve()) in err
    assert releases.RELEASES["0.3.1"][:12] in err and "simulate --force" in err and f"v{__version__}" in err
    err = note_for({**ident, "generator": "0.2.0", "commit": "0123456789abcdef"})
    assert "simulator v0.2.0 (commit 0123456789ab" in err and "git checkout 0123456789ab" in err
    assert note_for(ident) == ""


def test_episodes_whose_physics_contradicts_their_label_are_listed(tmp_path):
    """`simulate` warns about these: a normal episode past a joint limit, faster than a joint's speed limit or with
    a grasp on nothing, a failure that never happened. A collision pushed past a limit or beyond a speed limit, a
    failed grasp that is the failure, and a v0.2 record (no excursion field) with good grasps are not listed."""
    from madri_core.sim.dataset import suspect_episodes
    ok = [{"ok": True}, {"ok": True}]
    infos = {"n_ok": ("", 0.0, ok, [0.0] * 7), "n_limit": ("", None, ok, [0, 0, 0, 0.12, 0, 0, 0]),
             "n_grasp": ("", None, [{"ok": False}], [0.0] * 7), "c_pushed": ("collision", 7.2, ok, [0, 0, 0, 0.1, 0, 0, 0]),
             "g_failed": ("failed_grasp", 3.7, [{"ok": False}], [0.0] * 7), "d_never": ("drop_cup", None, [{"ok": False}], [0.0] * 7),
             "old_v02": ("", None, ok, None)}
    speeds = {"n_ok": [0.5, 0.9, 0.3, 0.99, 0.2, 0.6, 0.4], "n_fast": [0.5, 0.9, 0.3, 1.62, 0.2, 0.6, 0.4],
              "c_pushed": [0, 0, 0, 6.0, 0, 0, 0]}
    infos["n_fast"] = ("", None, ok, [0.0] * 7)
    for name, (kind, onset, grasps, exc) in infos.items():
        (tmp_path / "episodes" / name).mkdir(parents=True)
        info = {"anomaly_type": kind or None, "anomaly_onset_s": onset, "grasps": grasps}
        if exc is not None:
            info["joint_limit_excursion_rad"] = exc
        if name in speeds:
            info["joint_speed_ratio"] = speeds[name]
        (tmp_path / "episodes" / name / "info.json").write_text(json.dumps(info))
    found = suspect_episodes(tmp_path)
    assert set(found) == {"n_limit", "n_grasp", "d_never", "n_fast"}
    assert "joint 4 moved at 1.62 times its speed limit" in found["n_fast"]
    assert "joint 4 passed its limit by 0.120 rad" in found["n_limit"] and "closed on nothing" in found["n_grasp"]
    assert "drop_cup never happened" in found["d_never"]
