"""The simulator's models of imperfect sensors and generators, and scene variations: the torque sensor's
noise and drifting bias, the scene-graph generator's persistent errors, a scene file."""
import json

import numpy as np
import pytest

from madri_core.ingest.clips import iter_frames
from madri_core.ingest.contract import FRANKA_STATE_TOPIC
from madri_core.ingest.graphs import frame_matrices
from madri_core.sim import franka
from madri_core.sim.config import REAL_TAU_J_NOISE, SceneConfig, load_scene
from madri_core.sim.dataset import Options, generate_episode
from madri_core.sim.participants import plan_episodes
from madri_core.sim.scene_graph import GeneratorNoise, clip_distance
from madri_core.vocab import AG_OBJECTS, AG_PREDICATES

from .bags import read_field
from .conftest import episode_info


def _robust_sigma(x):
    """The anchors' estimator: robust sigma of first differences / sqrt(2) (MAD * 1.4826)."""
    d = np.diff(x, axis=0)
    return 1.4826 * np.median(np.abs(d - np.median(d, 0)), 0) / np.sqrt(2)


def test_torque_sensor_model_has_the_configured_noise_bias_and_resolution():
    noise, bias = np.array(REAL_TAU_J_NOISE), np.array([0.2, 0.4, 0.2, 0.3, 0.05, 0.05, 0.05])
    t = np.arange(0, 20000, 1 / 30)  # 1000 bias time constants
    y, b = franka.measure_torques(np.zeros((len(t), 7)), t, noise, bias, 20.0, 0.001, np.random.default_rng(0))
    np.testing.assert_allclose(_robust_sigma(y), noise, rtol=0.05)  # what the anchors measured on a real log
    np.testing.assert_allclose((y - b).std(0), noise, rtol=0.03)
    np.testing.assert_allclose(b.std(0), bias, rtol=0.1)  # the bias's stationary spread
    lag = int(20.0 * 30)  # its autocorrelation after one time constant: exp(-1)
    r = [np.corrcoef(b[:-lag, j], b[lag:, j])[0, 1] for j in range(7)]
    assert np.mean(r) == pytest.approx(np.exp(-1), abs=0.04) and min(r) > 0.2
    assert np.allclose(y / 0.001, np.round(y / 0.001), atol=1e-6)  # quantised to the resolution
    # a longer recording of the same episode begins with the same noise (twins share their samples' noise)
    y2, _ = franka.measure_torques(np.zeros((100, 7)), t[:100], noise, bias, 20.0, 0.001, np.random.default_rng(0))
    assert np.array_equal(y2, y[:100])


def test_bag_torques_carry_the_configured_noise_over_the_applied_torque(smoke, manifest):
    """From the files alone: tau_J (measured) minus tau_J_d (the motor torque the physics applied) is the
    sensor's bias + noise; its spread per joint is the configured one and its mean the recorded bias."""
    res = []
    for _, row in manifest.iterrows():
        _, tau_j = read_field(smoke / row["bag"], FRANKA_STATE_TOPIC, "tau_J")
        _, applied = read_field(smoke / row["bag"], FRANKA_STATE_TOPIC, "tau_J_d")
        r = tau_j - applied
        se = np.asarray(SceneConfig().torque_noise) / np.sqrt(len(r))  # the white noise's share of the mean
        assert np.all(np.abs(r.mean(0) - episode_info(smoke, row)["torque_bias_mean_nm"]) < 4 * se + 1e-3)
        res.append(r)
    sigma = np.median([_robust_sigma(r) for r in res], axis=0)
    np.testing.assert_allclose(sigma, SceneConfig().torque_noise, rtol=0.15)


def _constant_scene(frames, n_rel=6):
    objs = ["cup/glass/bottle", "box", "table", "light", "floor", "book"][:n_rel]
    return [[("person", AG_PREDICATES[i], o, 1.0) for i, o in enumerate(objs)] for _ in range(frames)]


def _matrices(graphs):
    oi, pi = {o: i for i, o in enumerate(AG_OBJECTS)}, {p: i for i, p in enumerate(AG_PREDICATES)}
    m = np.zeros((len(graphs), len(AG_OBJECTS), len(AG_PREDICATES)), np.float32)
    for n, g in enumerate(graphs):
        for s, p, o, sc in g:
            if s == "person":
                m[n, oi[o], pi[p]] = max(m[n, oi[o], pi[p]], sc)
    return np.arange(len(graphs)) / 15, m


@pytest.mark.parametrize("rate, run", [(0.2, 45.0), (0.3, 10.0), (0.2, 1.0)])
def test_generator_misses_persist_through_the_clip_maximum_by_the_configured_amount(rate, run):
    """A relation true over a whole clip is absent from the clip's maximum only when it is missed in all 32
    frames: rate * (1 - 1/run)^31 for the persistent model; with runs of 1 frame (independent errors) ~0."""
    cfg = SceneConfig(sg_miss_rate=rate, sg_miss_run=run, sg_drop_rate=0.0, sg_confuse_rate=0.0, sg_false_rate=0.0)
    clean = _constant_scene(32 * 600)
    gen = GeneratorNoise(cfg, np.random.default_rng(1))
    noisy = [gen(g) for g in clean]
    frames = np.array([len(g) for g in noisy])
    assert frames.mean() / 6 == pytest.approx(1 - rate, abs=0.02)  # the stationary per-frame miss rate
    t, mc = _matrices(clean)
    d = clip_distance(t, mc, _matrices(noisy)[1])
    expected = rate * (1 - 1 / run) ** 31
    assert d["missed_share"] == pytest.approx(expected, abs=0.015)
    assert d["false_per_clip"] == 0
    if run == 1.0:
        assert d["missed_share"] < 1e-3


def test_false_relations_live_for_runs_and_score_like_true_ones():
    cfg = SceneConfig(sg_miss_rate=0.0, sg_drop_rate=0.0, sg_confuse_rate=0.0, sg_false_rate=1.5, sg_false_run=30.0,
                      sg_false_score=0.6, sg_score_jitter=0.12)
    clean = _constant_scene(32 * 400)
    gen = GeneratorNoise(cfg, np.random.default_rng(2))
    noisy = [gen(g) for g in clean]
    true = {t[:3] for t in clean[0]}
    false = [[x for x in g if x[:3] not in true] for g in noisy]
    assert np.mean([len(f) for f in false]) == pytest.approx(1.5, rel=0.15)  # alive at once
    scores = [x[3] for f in false for x in f]
    assert np.mean(scores) == pytest.approx(0.6, abs=0.03)
    true_scores = [x[3] for g in noisy for x in g if x[:3] in true]
    assert np.quantile(scores, 0.9) > np.quantile(true_scores, 0.25)  # they overlap the true relations' scores
    t, mc = _matrices(clean)
    d = clip_distance(t, mc, _matrices(noisy)[1])
    # union over a 32-frame clip of relations living 30 frames: about rate * (1 + 31 / run) per clip
    assert d["false_per_clip"] == pytest.approx(1.5 * (1 + 31 / 30), rel=0.2) and d["missed_share"] == 0


@pytest.mark.parametrize("rate, run", [(0.1, 30.0), (0.2, 8.0)])
def test_identity_swaps_exchange_two_objects_relations_for_runs_of_frames(rate, run):
    """A tracker's ID switch: while a pair is swapped, every relation of the one is reported for the other and
    back, the person stays the subject; per pair the stationary share is the rate, the mean run the run."""
    cfg = SceneConfig(sg_miss_rate=0.0, sg_drop_rate=0.0, sg_confuse_rate=0.0, sg_false_rate=0.0,
                      sg_swap_rate=rate, sg_swap_run=run)
    clean = _constant_scene(32 * 800, n_rel=2)  # the person with the cup (predicate 0) and the box (predicate 1)
    gen = GeneratorNoise(cfg, np.random.default_rng(4))
    noisy = [gen(g) for g in clean]
    cup, box = "cup/glass/bottle", "box"
    swapped = np.array([{(s, p, o) for s, p, o, _ in g} == {("person", AG_PREDICATES[0], box),
                                                            ("person", AG_PREDICATES[1], cup)} for g in noisy])
    plain = np.array([{(s, p, o) for s, p, o, _ in g} == {t[:3] for t in clean[0]} for g in noisy])
    assert (swapped | plain).all()  # nothing else happens to a frame: the pair is swapped whole or not at all
    assert swapped.mean() == pytest.approx(rate, abs=0.03)
    runs = np.diff(np.flatnonzero(np.diff(np.r_[0, swapped.astype(int), 0])))[::2]  # lengths of the swapped runs
    assert runs.mean() == pytest.approx(run, rel=0.3)
    # the clip maximum keeps the swap: both relations appear on both objects in a swapped clip
    t, mc = _matrices(clean)
    d = clip_distance(t, mc, _matrices(noisy)[1])
    assert d["false_per_clip"] > 0.5 * rate and d["missed_share"] > 0.5 * rate * (1 - 1 / run) ** 31


def test_no_swaps_leaves_the_generator_as_it_was():
    """sg_swap_rate 0 (the default) draws no random number: the same seed gives the same noisy graphs as a
    generator without the swap step, so datasets made before swaps existed are made again unchanged."""
    clean = _constant_scene(500, n_rel=5)
    gen_a, gen_b = GeneratorNoise(SceneConfig(), np.random.default_rng(5)), GeneratorNoise(SceneConfig(), np.random.default_rng(5))
    gen_b.swaps = lambda triplets: {}  # the path without the swap step at all
    assert [gen_a(g) for g in clean] == [gen_b(g) for g in clean]


def test_smoke_dataset_reports_its_noisy_to_clean_clip_distance(smoke, manifest):
    for _, row in manifest.iterrows():
        info = episode_info(smoke, row)
        t, clean = frame_matrices(smoke / row["scene_graph_clean"])
        assert clip_distance(t, clean, frame_matrices(smoke / row["scene_graph"])[1]) == info["scene_graph_clip_distance"]
    share = [episode_info(smoke, r)["scene_graph_clip_distance"]["missed_share"] for _, r in manifest.iterrows()]
    assert 0.02 < np.mean(share) < 0.4  # the defaults survive the clip maximum (independent errors would not)


def test_scene_file_changes_the_frames_and_the_camera_and_is_recorded(tmp_path, smoke, manifest):
    scene_file = tmp_path / "bright_lab.yaml"
    scene_file.write_text("camera_eye: [1.6, 1.2, 1.8]\nfov: 50\nlight_color: [1.0, 0.9, 0.8]\nshirt: [0.9, 0.1, 0.1]\n"
                          "clutter: 3\nrobot_speed: 1.25\ntorque_noise: [0, 0, 0, 0, 0, 0, 0]\ntorque_bias: [0, 0, 0, 0, 0, 0, 0]\n")
    scene = load_scene(scene_file)
    assert scene.name == "bright_lab" and scene.fov == 50 and scene.clutter == 3
    spec = plan_episodes("smoke", 0, scene=scene)[1]
    row = generate_episode(spec, tmp_path / spec.episode, Options(profile="smoke", scene=scene), 1_800_000_000)
    assert row["scene"] == "bright_lab"
    info = json.loads((tmp_path / spec.episode / "info.json").read_text())
    base = episode_info(smoke, manifest.iloc[1])
    assert info["scene"] == scene.as_dict() and base["scene"]["name"] == "default"
    assert np.linalg.norm(np.subtract(info["camera"]["eye"], [1.6, 1.2, 1.8])) < 0.2
    assert np.linalg.norm(np.subtract(base["camera"]["eye"], [1.9, 0.7, 1.6])) < 0.2
    assert abs(info["camera"]["fov"] - 50) <= 2 and abs(base["camera"]["fov"] - 58) <= 2
    assert info["planned_end_s"] < base["planned_end_s"] - 2  # the faster robot
    a = next(iter_frames(tmp_path / spec.episode / "video.mp4"))[1].to_ndarray(format="rgb24")
    b = next(iter_frames(smoke / manifest.iloc[1]["video"]))[1].to_ndarray(format="rgb24")
    assert a.shape == b.shape and np.abs(a.astype(int) - b.astype(int)).mean() > 10
    _, tau_j = read_field(tmp_path / spec.episode / "robot_bag", FRANKA_STATE_TOPIC, "tau_J")
    _, applied = read_field(tmp_path / spec.episode / "robot_bag", FRANKA_STATE_TOPIC, "tau_J_d")
    assert np.abs(_robust_sigma(tau_j - applied)).max() < 1e-3  # a noise-free sensor, as the file said


@pytest.mark.parametrize("text, message", [
    ("fov: 500\n", "fov: must lie in [10, 150]"),
    ("camera_eye: [1, 2]\n", "camera_eye: must be a list of 3 numbers"),
    ("colour: red\n", "unknown scene field(s) ['colour']"),
    ("sg_miss_rate: 2\n", "sg_miss_rate: is a probability in [0, 1]"),
    ("- just\n- a list\n", "a scene file is a flat mapping"),
    ("fov: [\n", "not valid YAML"),
    ("!!python/object/apply:os.system ['true']\n", "not valid YAML"),
])
def test_bad_scene_files_name_the_file_and_the_field(tmp_path, text, message):
    f = tmp_path / "lab.yaml"
    f.write_text(text)
    with pytest.raises(ValueError, match="lab.yaml") as e:
        load_scene(f)
    assert message in str(e.value)


def test_the_shipped_other_lab_is_a_valid_scene_that_differs_where_it_says():
    """scenes/other_lab.yaml (the lab the detectors are tried in after the default one) loads, and changes the
    camera, the light, the clutter and the robot's speed, nothing it does not name."""
    from pathlib import Path
    scene = load_scene(Path(__file__).parents[1] / "scenes" / "other_lab.yaml")
    base = SceneConfig()
    changed = {k for k, v in scene.as_dict().items() if v != base.as_dict()[k]}
    assert scene.name == "other_lab"
    assert changed == {"name", "camera_eye", "fov", "light_color", "ambient", "diffuse", "clutter", "robot_speed"}
