"""Live monitoring on the smoke sweep's run: export -> load -> monitor, as a user runs it.

The bundle round trip gives the detectors' own scores; a bundle holding a pickle or a tampered file is
refused before anything is deserialised; streaming a recording gives the batch pipeline's scores on a
clip table cut at the same stride; an arm stream that stops switches to the detector without it and back;
--realtime keeps pace; a truncated video or a bag that ends early ends the monitor cleanly; the MLflow
registered model predicts the same scores."""
import json
import os
import pickle
import shutil
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pandas as pd
import pytest

from madri_core.live import bundle as B

pytestmark = pytest.mark.e2e
STRIDE = 8


def _cli(*args, **kw):
    return subprocess.run([sys.executable, "-m", "madri_core", *args], capture_output=True, text=True, **kw)


def _export(sweep, smoke, tmp_path_factory, model: str) -> Path:
    assert sweep.returncode == 0, sweep.stderr[-2000:]
    out = tmp_path_factory.mktemp("bundle") / model
    r = _cli("export", "--params", "smoke.yaml", "--data", str(smoke), "--model", model, "--out", str(out),
             "--stride", str(STRIDE), "--quiet")
    assert r.returncode == 0, r.stdout[-2000:] + r.stderr[-3000:]
    assert "alarm when" in r.stdout
    return out


@pytest.fixture(scope="module")
def bundle_dir(sweep, smoke, tmp_path_factory):
    return _export(sweep, smoke, tmp_path_factory, "all")


@pytest.fixture(scope="module")
def run_params(smoke):
    from madri_core import params as P
    return P.with_overrides(P.load("smoke.yaml"), {"data_dir": str(smoke)})


def _episode(smoke, kind):
    m = pd.read_csv(smoke / "manifest.csv", keep_default_na=False, dtype=str)
    r = m[(m.participant == "P3") & (m.anomaly_type == kind)].iloc[0]
    return {"episode": r.episode, "video": smoke / r.video, "bag": smoke / r.bag, "scene_graph": smoke / r.scene_graph,
            "video_start_s": float(r.video_start_s)}


def test_the_bundle_is_json_and_safetensors_and_scores_as_the_detectors_do(bundle_dir, run_params):
    from madri_core import paths
    from madri_core.detectors import Detector
    from madri_core.pipeline.extract import feature_table
    files = sorted(p.name for p in bundle_dir.iterdir())
    assert all(f.endswith((".json", ".safetensors")) for f in files), files
    meta = json.loads((bundle_dir / "bundle.json").read_text())
    # the model and every fitted sub-model of its modalities
    assert set(meta["detectors"]) == {"all", "vision+sensor", "vision+scene_graph", "vision", "sensor", "scene_graph"}
    assert meta["preprocess"]["stride"] == STRIDE and meta["calibration"]["participants"] == ["P2"]
    b = B.load(bundle_dir)
    t = feature_table(run_params, progress=False)
    for name, d in b.detectors.items():
        X = np.hstack([t.blocks[k] for k in d.blocks])
        X = X[np.isfinite(X).all(1)]
        want = Detector.load(paths.detector_file(run_params["name"], name)).decision_function(X)
        np.testing.assert_array_equal(d.score(X), want)
        assert d.rule.k >= 1 and 0 < d.rule.alpha < 1
        assert np.all(np.diff(d.calibration.pooled) >= 0) and len(d.calibration.pooled) == d.info["calibration"]["calibration_clips"]


def test_a_bundle_written_before_detectors_carried_their_state_still_loads_and_scores_the_same(bundle_dir, tmp_path):
    """Bundles of the earlier layout describe each autoencoder by `config` and `input_dim` (no `class` and
    `state`); the tensors are the same: such a bundle loads and scores as the new one does."""
    old = tmp_path / "old"
    shutil.copytree(bundle_dir, old)
    meta = json.loads((old / "bundle.json").read_text())
    for d in meta["detectors"].values():
        st = d.pop("state")
        assert d.pop("class") == "FeatureAEDetector"
        d["config"], d["input_dim"] = st["config"], st["input_dim"]
    (old / "bundle.json").write_text(json.dumps(meta))
    new, before = B.load(bundle_dir), B.load(old)
    rng = np.random.default_rng(0)
    for name, d in new.detectors.items():
        X = rng.normal(size=(4, sum(d.blocks.values()))).astype(np.float32)
        np.testing.assert_array_equal(before.detectors[name].score(X), d.score(X))
        assert before.detectors[name].detector.threshold_ == d.detector.threshold_


class _Boom:
    def __reduce__(self):
        return (os.system, (f"touch {os.environ.get('BOOM_MARK', '/tmp/madri-boom')}",))


def test_a_bundle_holding_a_pickle_or_a_tampered_file_is_refused_without_running_it(bundle_dir, tmp_path, monkeypatch):
    mark = tmp_path / "ran"
    monkeypatch.setenv("BOOM_MARK", str(mark))
    evil = pickle.dumps(_Boom())
    # 1. an extra pickle file
    a = tmp_path / "a"
    shutil.copytree(bundle_dir, a)
    (a / "detector.joblib").write_bytes(evil)
    with pytest.raises(B.BundleError, match=r"detector\.joblib.*refusing"):
        B.load(a)
    # 2. a weights file tampered with (one byte)
    b = tmp_path / "b"
    shutil.copytree(bundle_dir, b)
    f = b / "detector-all.safetensors"
    raw = bytearray(f.read_bytes())
    raw[-5] ^= 0xFF
    f.write_bytes(bytes(raw))
    with pytest.raises(B.BundleError, match="sha256 differs"):
        B.load(b)
    # 3. a pickle under a weights file's name, with its sha256 put into the manifest
    c = tmp_path / "c"
    shutil.copytree(bundle_dir, c)
    (c / "backbone.safetensors").write_bytes(evil)
    meta = json.loads((c / "bundle.json").read_text())
    meta["files"]["backbone.safetensors"] = B._sha(c / "backbone.safetensors")
    (c / "bundle.json").write_text(json.dumps(meta))
    with pytest.raises(B.BundleError, match="not a readable safetensors file"):
        B.load(c)
    # 4. a manifest listing a file outside the bundle
    meta["files"]["../../x.safetensors"] = "0"
    (c / "bundle.json").write_text(json.dumps(meta))
    with pytest.raises(B.BundleError, match="inside the bundle"):
        B.verify(c)
    assert not mark.exists()


def _batch_scores(b, run_params, episode, mode="fp32"):
    """The batch pipeline on a clip table cut at the monitor's stride: the same clips, their scores."""
    import torch

    from madri_core import features as fx
    from madri_core.ingest import table as tables
    from madri_core.ingest.preprocess import Preprocess
    q = {**run_params, "clip_stride": STRIDE}
    t = tables.load(Path(q["data_dir"]), q, progress=False)  # (the cache: built once for both cases)
    rows = np.flatnonzero((t.clips.episode == episode).to_numpy())
    pre = b.meta["preprocess"]
    feats, _ = fx.extract(b.backbone, t, Preprocess(pre["resize"], pre["crop"], pre["frames_kept"]), 8, mode,
                          rows, progress=False)
    out = []
    for i, r in enumerate(rows):
        have = {"vision": feats[i]}
        for k in ("sensor", "scene_graph"):
            if np.isfinite(t.blocks[k][r]).all():
                have[k] = t.blocks[k][r]
        d = b.detector_for(set(have))
        x = np.concatenate([have[k] for k in d.blocks])[None]
        out.append({"start_s": t.clips.start_s.iloc[r], "detector": d.name, "score": float(d.score(x)[0])})
    del torch
    return pd.DataFrame(out)


@pytest.mark.parametrize("kind", ["drop_cup", "joint_fault"])
def test_streaming_a_recording_gives_the_batch_scores_clip_for_clip(bundle_dir, run_params, smoke, kind):
    from madri_core.live.monitor import Decision, Monitor
    from madri_core.live.replay import replay
    ep = _episode(smoke, kind)
    b = B.load(bundle_dir)
    m = Monitor(b, video_start_s=ep["video_start_s"])
    res = replay(m, ep["video"], ep["bag"], ep["scene_graph"])
    live = pd.DataFrame([{"start_s": d.start_s, "detector": d.detector, "score": d.score}
                         for d in res["outputs"] if isinstance(d, Decision)])
    batch = _batch_scores(b, run_params, ep["episode"])
    assert len(live) == len(batch) > 5
    np.testing.assert_allclose(live.start_s, batch.start_s, atol=1e-9)
    assert list(live.detector) == list(batch.detector)
    np.testing.assert_allclose(live.score, batch.score, rtol=1e-4, atol=1e-6)
    if kind == "joint_fault":  # the arm's bag ends after the safety stop: the rest is scored without it
        assert live.detector.iloc[0] == "all" and live.detector.iloc[-1] == "vision+scene_graph"
        assert any(o.get("event") == "silent" and o["stream"] == "arm" for o in res["outputs"] if isinstance(o, dict))


def test_a_bundle_on_openvino_streams_the_batch_pipelines_openvino_scores(bundle_dir, run_params, smoke):
    """The bundle's inference mode decides the monitor's backbone path: with `openvino` (converted when the
    monitor starts) its scores are the batch pipeline's in the same mode, and lie near the fp32 ones."""
    from madri_core.live.monitor import Decision, Monitor
    from madri_core.live.replay import replay
    ep = _episode(smoke, "drop_cup")
    b = B.load(bundle_dir)
    b.meta["backbone"]["inference_mode"] = "openvino"
    m = Monitor(b, video_start_s=ep["video_start_s"])
    assert m._openvino is not None
    res = replay(m, ep["video"], ep["bag"], ep["scene_graph"])
    live = pd.DataFrame([{"start_s": d.start_s, "score": d.score} for d in res["outputs"] if isinstance(d, Decision)])
    batch = _batch_scores(b, run_params, ep["episode"], mode="openvino")
    assert len(live) == len(batch) > 5
    np.testing.assert_allclose(live.score, batch.score, rtol=1e-5, atol=1e-7)
    np.testing.assert_allclose(live.score, _batch_scores(b, run_params, ep["episode"]).score, rtol=1e-3, atol=1e-5)


def test_an_arm_stream_that_stops_switches_to_the_remaining_modalities_and_back(bundle_dir, smoke):
    import heapq

    from madri_core.live.monitor import Decision, Monitor
    from madri_core.live.replay import SENSOR, bag_messages, bag_topics, scene_frames, video_frames
    ep = _episode(smoke, "drop_cup")
    b = B.load(bundle_dir)
    m = Monitor(b, video_start_s=ep["video_start_s"])
    topics = bag_topics(ep["bag"])
    m.select_topics(topics)
    gap = (ep["video_start_s"] + 4.0, ep["video_start_s"] + 8.0)  # the arm's topics silent for 4 s
    sensors = ((t, k, it) for t, k, it in bag_messages(ep["bag"], topics, []) if not gap[0] <= t < gap[1])
    out = []
    for clock, kind, item in heapq.merge(video_frames(ep["video"], ep["video_start_s"], []), sensors,
                                         scene_frames(ep["scene_graph"], ep["video_start_s"]), key=lambda x: x[:2]):
        if kind == SENSOR:
            m.push_sensor(item[0], clock, item[1])
        elif kind == 1:
            m.push_scene_graph_matrix(*item)
        else:
            out += m.push_frame(*item)
    out += m.close()
    dec = [o for o in out if isinstance(o, Decision)]
    ev = [o for o in out if isinstance(o, dict)]
    inside = [d for d in dec if d.start_s >= 4.0 and d.end_s <= 8.0]  # (a clip reaching into the gap by less than
    after = [d for d in dec if d.start_s >= 8.0]                       # sensor_max_gap_s keeps its sensors)
    before = [d for d in dec if d.end_s <= 4.0]
    assert before and all(d.detector == "all" for d in before)
    assert inside and all(d.detector == "vision+scene_graph" and d.missing == ["sensor"] for d in inside)
    assert after and all(d.detector == "all" for d in after)
    kinds = [(e["event"], e["stream"]) for e in ev]
    assert ("silent", "arm") in kinds and ("resumed", "arm") in kinds
    silent = next(e for e in ev if e["event"] == "silent")
    assert 4.0 <= silent["t"] <= 4.0 + 0.5 + 0.2


@pytest.fixture(scope="module")
def fused_bundle_dir(sweep, smoke, tmp_path_factory):
    return _export(sweep, smoke, tmp_path_factory, "phase_mass")


def _batch_fused_scores(b, run_params, episode) -> pd.DataFrame:
    """The batch pipeline's scores of one recording cut at the monitor's stride for a fused bundle: the clip
    table's blocks (its `silence` gaps, its `dynamics`), the phase decoded online as the bundle's calibration decodes it and
    the seconds in it, each clip beside its filter's previous one; a block the clip lacks left NaN."""
    from madri_core import features as fx
    from madri_core.ingest import table as tables
    from madri_core.ingest.preprocess import Preprocess
    from madri_core.pipeline.extract import phase_blocks, sequence_block
    q = {**run_params, "clip_stride": STRIDE}
    t = tables.load(Path(q["data_dir"]), q, progress=False)
    rows = np.flatnonzero((t.clips.episode == episode).to_numpy())
    pre = b.meta["preprocess"]
    # one clip a batch, as the monitor runs the backbone: the same kernels give the same logits, so a phase that
    # the online decoder finds nearly tied cannot fall one way here and the other way live
    feats, info = fx.extract(b.backbone, t, Preprocess(pre["resize"], pre["crop"], pre["frames_kept"]), 1, "fp32",
                             rows, progress=False, logits=True)
    from madri_core.pipeline.detect import sensor_groups, split_groups
    clips = t.clips.iloc[rows].reset_index(drop=True)
    interleave = run_params["clip_stride"] // STRIDE
    blocks = {"vision": feats, **phase_blocks(clips, info["logits"], b.grammar, interleave),
              "sequence": sequence_block(clips, feats, interleave),
              "silence": t.blocks["silence"][rows], "scene_graph": t.blocks["scene_graph"][rows],
              "effort": t.blocks["effort"][rows], "motion": t.blocks["motion"][rows],
              **split_groups({k: t.blocks[k][rows] for k in ("sensor", "dynamics")}, sensor_groups(t, q),
                             run_params["sensor_bins"])}
    d = b.detectors[b.model]
    X = np.hstack([blocks[k] for k in d.blocks])
    stream = clips.episode.to_numpy(), clips.end_s.to_numpy(float)  # the recording, as the monitor streams it
    evidence = pd.DataFrame({k: -np.log10(v) for k, v in d.detector.stream_block_pvalues(X, *stream).items()})
    score = d.detector.stream_scores(X, *stream)
    return pd.DataFrame({"start_s": clips.start_s, "score": score, "phase": blocks["phase"][:, 0]}).join(
        evidence.add_prefix("ev:"))


def test_a_fused_bundle_streams_the_batch_scores_and_a_stopped_arm_is_evidence_not_a_fallback(
        fused_bundle_dir, run_params, smoke):
    """The joint fault's arm topics stop after the safety stop: the fused bundle keeps scoring every clip with
    the blocks it has (never dropping to another detector), the watchdog's evidence after the stop is far
    above its evidence on any clip before the fault; each clip but a filter's first is scored beside its
    filter's previous clip (the sequence block); live = batch clip for clip."""
    from madri_core.live.monitor import Decision, Monitor
    from madri_core.live.replay import replay
    meta = json.loads((fused_bundle_dir / "bundle.json").read_text())
    assert set(meta["detectors"]) == {"phase_mass"} and meta["detectors"]["phase_mass"]["class"] == "FusedDetector"
    ep = _episode(smoke, "joint_fault")
    b = B.load(fused_bundle_dir)
    res = replay(Monitor(b, video_start_s=ep["video_start_s"]), ep["video"], ep["bag"], ep["scene_graph"])
    dec = [d for d in res["outputs"] if isinstance(d, Decision)]
    live = pd.DataFrame([{"start_s": d.start_s, "score": d.score, "fired": d.fired, "missing": d.missing,
                          "detector": d.detector, "silence": d.errors["silence"], "sequence": d.errors["sequence"],
                          "scene_mass": d.errors["scene_mass"]}
                         for d in dec])
    batch = _batch_fused_scores(b, run_params, ep["episode"])
    assert len(live) == len(batch) > 5 and set(live.detector) == {"phase_mass"}
    np.testing.assert_allclose(live.start_s, batch.start_s, atol=1e-9)
    # clip for clip, every clip: what differs, block by block, goes into the failure
    close = np.isclose(live.score, batch.score, rtol=1e-4, atol=1e-6)
    if not close.all():
        ev = pd.DataFrame([{"clip": i, "action": dec[i].action, **{f"ev:{k}": v for k, v in dec[i].errors.items()}}
                           for i in np.flatnonzero(~close)]).set_index("clip")
        pytest.fail(f"live != batch on clips {np.flatnonzero(~close).tolist()}\nlive:\n{ev.round(3).to_string()}\n"
                    f"batch:\n{batch[~close].round(3).to_string()}")
    info = json.loads((Path(ep["video"]).with_name("info.json")).read_text())
    stopped = live.start_s > info["sensor_end_s"] + 0.5
    assert stopped.sum() >= 2 and all({"sensor.0", "sensor.1", "dynamics.0", "dynamics.1", "effort", "motion"} <= set(m)
                                      for m in live.missing[stopped])
    assert not any("effort" in m for m in live.missing[live.start_s + 2.2 < info["sensor_end_s"]])  # the torques' model scored
    # context across clips: every clip but each filter's first is scored beside the one before it
    interleave = run_params["clip_stride"] // STRIDE
    assert live.sequence[:interleave].isna().all() and np.isfinite(live.sequence[interleave:]).all()
    onset = float(pd.read_csv(smoke / "manifest.csv", keep_default_na=False).set_index("episode")
                  .loc[ep["episode"], "anomaly_onset_s"])
    before = live.start_s + 32 / 15 < onset
    assert live.silence[stopped].min() > max(5.0, 3 * live.silence[before].max())  # the watchdog's evidence
    assert np.isfinite(live.scene_mass).all()  # the relation mass, computed from the scene graph live as in batch


def test_a_fused_bundle_with_or_without_evidence_over_time_streams_the_batch_scores_of_the_whole_recording(
        fused_bundle_dir, run_params, smoke):
    """The bundle accumulates each block's evidence over the last `fused_window_s` seconds of its stream (the
    test above: live = batch with it); set to score each clip on its own (`window_s` 0), the monitor gives the
    batch pipeline's per-clip scores of the whole recording (the arm falling silent mid-recording included),
    and those differ from the accumulated ones."""
    from madri_core.live.monitor import Decision, Monitor
    from madri_core.live.replay import replay
    ep = _episode(smoke, "joint_fault")
    b = B.load(fused_bundle_dir)
    det = b.detectors[b.model].detector
    assert det.window_s == run_params["fused_window_s"] > 0
    accumulated = _batch_fused_scores(b, run_params, ep["episode"])
    det.window_s = 0.0
    res = replay(Monitor(b, video_start_s=ep["video_start_s"]), ep["video"], ep["bag"], ep["scene_graph"])
    live = np.array([d.score for d in res["outputs"] if isinstance(d, Decision)])
    batch = _batch_fused_scores(b, run_params, ep["episode"])
    assert len(live) == len(batch) > 5
    close = np.isclose(live, batch.score, rtol=1e-4, atol=1e-6)
    assert close.all(), f"live and batch differ on clips {np.flatnonzero(~close).tolist()}"
    assert not np.allclose(batch.score, accumulated.score, rtol=1e-3)


def _cut_video(src_path: Path, dst: Path, keep: float) -> Path:
    """A recording cut off mid-write: the video remuxed to Matroska (readable while it grows), truncated."""
    import av
    with av.open(str(src_path)) as src, av.open(str(dst), "w", format="matroska") as out:
        s = out.add_stream_from_template(src.streams.video[0])
        for pkt in src.demux(src.streams.video[0]):
            if pkt.dts is None:
                continue
            pkt.stream = s
            out.mux(pkt)
    raw = dst.read_bytes()
    dst.write_bytes(raw[: int(len(raw) * keep)])
    return dst


def test_the_cli_monitors_a_recording_and_writes_its_outputs(bundle_dir, smoke, tmp_path):
    ep = _episode(smoke, "drop_cup")
    out = tmp_path / "mon"
    r = _cli("monitor", "--bundle", str(bundle_dir), "--data", str(smoke), "--episode", ep["episode"], "--out", str(out))
    assert r.returncode == 0, r.stderr[-3000:]
    lines = [json.loads(x) for x in (out / "decisions.jsonl").read_text().splitlines()]
    clips = [x for x in lines if x["type"] == "clip"]
    assert len(clips) > 5 and all({"score", "p_value", "alarm", "fired", "shares", "action", "latency_s"} <= set(c)
                                  for c in clips)
    assert sum(" s " in x and "score" in x for x in r.stdout.splitlines()) == len(clips)  # one line per clip
    duration = max(c["end_s"] for c in clips)
    frames = pd.read_csv(out / "frames.csv")
    assert len(frames) == round(duration * 15) and frames.score_max.notna().all()
    assert (out / "timeline.png").stat().st_size > 10_000
    s = json.loads((out / "summary.json").read_text())
    assert s["clips"] == len(clips) and s["latency_p95_s"] > 0


def test_a_truncated_video_at_real_time_keeps_pace_and_ends_cleanly_with_what_it_saw(bundle_dir, smoke, tmp_path):
    ep = _episode(smoke, "drop_cup")
    cut = _cut_video(ep["video"], tmp_path / "cut.mkv", keep=0.35)
    out = tmp_path / "mon"
    t0 = time.perf_counter()
    r = _cli("monitor", "--bundle", str(bundle_dir), "--video", str(cut), "--bag", str(ep["bag"]), "--realtime",
             "--video-start-s", str(ep["video_start_s"]), "--out", str(out), "--quiet")
    wall = time.perf_counter() - t0
    assert r.returncode == 0, r.stderr[-3000:]
    clips = [json.loads(x) for x in (out / "decisions.jsonl").read_text().splitlines()]
    clips = [c for c in clips if c["type"] == "clip"]
    s = json.loads((out / "summary.json").read_text())
    n_full = (ep_duration(smoke, ep["episode"]) * 15 - 32) / STRIDE + 2  # the whole recording's clips (+ padded)
    assert 0 < len(clips) < 0.6 * n_full
    assert wall >= max(c["end_s"] for c in clips) - 0.5  # fed at wall-clock pace, not faster
    assert s["max_lag_s"] < 1.0, s  # and it kept up
    # a bag that is not a bag: a clear error naming it, not a traceback
    junk = tmp_path / "junk.bag"
    junk.write_bytes(b"not a bag")
    r = _cli("monitor", "--bundle", str(bundle_dir), "--video", str(ep["video"]), "--bag", str(junk), "--quiet",
             "--video-start-s", "0", "--out", str(tmp_path / "j"))
    assert r.returncode == 2 and "junk.bag" in r.stderr and "Traceback" not in r.stderr


def ep_duration(smoke, episode) -> float:
    m = pd.read_csv(smoke / "manifest.csv", keep_default_na=False, dtype=str)
    return float(m[m.episode == episode].duration_s.iloc[0])


def test_the_registered_mlflow_model_predicts_the_monitors_scores(bundle_dir, smoke, tmp_path):
    import mlflow

    from madri_core import tracking
    from madri_core.live import pyfunc
    ep = _episode(smoke, "drop_cup")
    tracking.setup()
    uri = pyfunc.log_and_register(bundle_dir, "madri-test-all")
    assert uri.startswith("models:/madri-test-all/")
    model = mlflow.pyfunc.load_model(uri)
    got = model.predict(pd.DataFrame({"video": [str(ep["video"])], "bag": [str(ep["bag"])],
                                      "scene_graph": [str(ep["scene_graph"])]}))
    from madri_core.live.monitor import Decision, Monitor
    from madri_core.live.replay import replay
    res = replay(Monitor(B.load(bundle_dir), video_start_s=ep["video_start_s"]), ep["video"], ep["bag"], ep["scene_graph"])
    want = [d.score for d in res["outputs"] if isinstance(d, Decision)]
    np.testing.assert_allclose(got.score.to_numpy(), want, rtol=1e-6)
    assert {"p_value", "alarm", "err_vision", "err_sensor", "err_scene_graph"} <= set(got.columns)


def test_a_bundle_without_a_detector_for_the_modalities_at_hand_says_which_clips_it_left_unscored(bundle_dir, smoke):
    from madri_core.live.monitor import Decision, Monitor
    from madri_core.live.replay import replay
    b = B.load(bundle_dir)
    b.detectors = {"sensor": b.detectors["sensor"]}  # what a sensor-only bundle holds
    b.meta["model"] = "sensor"
    ep = _episode(smoke, "joint_fault")  # the arm's bag ends after the safety stop
    res = replay(Monitor(b, video_start_s=ep["video_start_s"]), ep["video"], ep["bag"], ep["scene_graph"])
    scored = [o for o in res["outputs"] if isinstance(o, Decision)]
    unscored = [o for o in res["outputs"] if isinstance(o, dict) and o["event"] == "unscored"]
    assert scored and unscored and min(u["end_s"] for u in unscored) > max(d.start_s for d in scored)
    with pytest.raises(B.BundleError, match="only the feature autoencoders"):
        B.sub_models("iforest", ["iforest", "vision"])


def test_monitor_eval_reports_the_trade_off_consistently(bundle_dir, smoke, tmp_path):
    from madri_core.live.calibrate import ALPHAS, WINDOWS
    out = tmp_path / "eval"
    r = _cli("monitor-eval", "--bundle", str(bundle_dir), "--data", str(smoke), "--participants", "P3", "--out",
             str(out), "--quiet")
    assert r.returncode == 0, r.stderr[-3000:]
    per = pd.read_csv(out / "recordings.csv", keep_default_na=False)
    summ = pd.read_csv(out / "summary.csv")
    trade = pd.read_csv(out / "tradeoff.csv")
    assert sorted(per.episode) == ["p3_t01", "p3_t02", "p3_t03", "p3_t04"]
    assert len(trade) == len(ALPHAS) * len(WINDOWS) and (out / "tradeoff.png").exists()
    rule = json.loads((bundle_dir / "bundle.json").read_text())["detectors"]["all"]["rule"]
    row = trade[(trade.alpha == rule["alpha"]) & (trade.k == rule["k"]) & (trade.n == rule["n"])].iloc[0]
    fa = summ[summ.kind == "false alarms"].value.iloc[0]
    assert row.false_alarms_per_min == pytest.approx(fa)
    assert row.detection_rate == pytest.approx(summ[summ.kind == "all failures"].value.iloc[0])
    assert per.false_alarms.sum() / per.normal_min.sum() == pytest.approx(fa)
    # one row per alarm event: the false ones are the recordings' false alarms, each names what fired
    from madri_core.live.evaluate import EVENT_COLUMNS
    ev = pd.read_csv(out / "events.csv", dtype={"false_alarm": bool})
    assert list(ev.columns) == EVENT_COLUMNS and ev.false_alarm.sum() == per.false_alarms.sum()
    assert set(ev.episode) <= set(per.episode) and set(ev.fired) <= {"vision", "sensor", "scene_graph"}
    # the verdict on the bundle's target, from the same counts (a smoke recording is far shorter than 30 minutes)
    from madri_core.events import target_verdict
    verdict = target_verdict(int(per.false_alarms.sum()), float(per.normal_min.sum()), 0.1)
    assert verdict != "met" and f"target 0.1 false alarms/min: {verdict}" in r.stdout


def test_a_per_phase_bundle_takes_each_clips_p_value_against_the_calibration_clips_of_its_action(
        sweep, smoke, run_params, tmp_path):
    """Exported with cross-calibration as if P1 and P3 were the training participants (the calibration half
    of P2's two smoke recordings alone gives no phase its 20 clips)."""
    from madri_core.live.calibrate import pvalues
    from madri_core.live.monitor import Decision, Monitor
    from madri_core.live.replay import replay
    p = {**run_params, "train_participants": ["P1", "P3"], "test_participants": []}
    out = B.export(p, "all", tmp_path / "phase", stride=STRIDE, progress=False, per_phase=True, cross=True)
    b = B.load(out)
    meta = b.meta["detectors"]["all"]["per_phase"]
    classes = b.meta["backbone"]["classes"]
    det = b.detectors["all"]
    assert meta["phases"] and {classes[a] for a in det.calibration.by_phase} == set(meta["phases"])
    assert all(n >= meta["min_per_phase"] for n in meta["phases"].values())
    assert sum(meta["phases"].values()) <= len(det.calibration.pooled)
    ep = _episode(smoke, "drop_cup")
    res = replay(Monitor(b, video_start_s=ep["video_start_s"]), ep["video"], ep["bag"], ep["scene_graph"])
    dec = [d for d in res["outputs"] if isinstance(d, Decision) and d.detector == "all"]
    assert len(dec) > 5
    own = 0
    for d in dec:
        a = classes.index(d.action)
        cal = det.calibration.by_phase.get(a, det.calibration.pooled)
        own += a in det.calibration.by_phase
        assert d.p_value == pytest.approx(float(pvalues(cal, [d.score])[0]), abs=1e-12)
    assert own  # some clips were judged against their own phase


def _sensor_clips(p: dict):
    """The run's clips cut at the monitor's stride: (sensor block, its complete rows, normal recordings, participant,
    the validation participants' calibration part)."""
    from madri_core.pipeline.data import clip_table, validation_parts
    t = clip_table({**p, "clip_stride": STRIDE}, False)
    X = t.blocks["sensor"]
    return (X, np.isfinite(X).all(1), (t.clips.anomaly_type == "").to_numpy(), t.clips.participant.astype(str).to_numpy(),
            validation_parts(t.clips, p)[1])


def test_cross_calibration_scores_each_training_participant_with_the_detector_refitted_without_them(
        sweep, run_params, tmp_path):
    """The smoke run trains on P1 alone; the bundle is exported as if P1 and P3 were its training
    participants, so each is scored by a detector fitted on the other. Its calibration scores are exactly
    the validation participant's scores from the run's detector and each training participant's from the
    refit that never saw them; with one training participant it is refused with a clear error."""
    from madri_core import paths
    from madri_core.detectors import Detector
    from madri_core.pipeline.detect import fit_without
    from madri_core.pipeline.extract import feature_table
    p = {**run_params, "train_participants": ["P1", "P3"], "test_participants": []}
    with pytest.raises(B.BundleError, match="at least 2"):
        B.export(run_params, "all", tmp_path / "one", stride=STRIDE, progress=False, cross=True)
    out = B.export(p, "all", tmp_path / "cross", stride=STRIDE, progress=False, cross=True)
    b = B.load(out)
    cal = b.meta["calibration"]
    assert cal["participants"] == ["P2", "P1", "P3"] and cal["cross"]["participants"] == ["P1", "P3"]
    X, ok, normal, who, cal_part = _sensor_clips(p)  # cal_part: P2's normal videos' calibration part, never
    train = feature_table(p)                          # early stopping's
    parts = [Detector.load(paths.detector_file(p["name"], "sensor")).decision_function(X[ok & cal_part])]
    for q in ("P1", "P3"):
        parts.append(fit_without(p, "sensor", train, q).decision_function(X[ok & normal & (who == q)]))
    det = b.detectors["sensor"]
    assert all(len(x) for x in parts)
    np.testing.assert_allclose(det.calibration.pooled, np.sort(np.concatenate(parts)), rtol=1e-6)
    # not the run's own detector on its training participant: that would be an in-sample score
    in_sample = Detector.load(paths.detector_file(p["name"], "sensor")).decision_function(X[ok & normal & (who == "P1")])
    assert not np.isin(np.round(in_sample, 9), np.round(det.calibration.pooled, 9)).all()
    assert det.info["calibration"]["calibration_clips"] == sum(len(x) for x in parts)


def test_with_cross_calibration_a_training_participants_calibration_recordings_are_scored_by_the_refit_without_them(
        sweep, run_params, smoke, tmp_path):
    """`export --cross-calibration --calibration-data`: a recording of the calibration dataset by a training
    participant is scored by the detector refitted without that person, as the run's own recordings of them are
    (the detector as it is learnt that person: their scores would run low); a validation participant's by the
    detector as it is."""
    from madri_core import paths
    from madri_core.detectors import Detector
    from madri_core.pipeline.detect import fit_without
    from madri_core.pipeline.extract import feature_table
    p = {**run_params, "train_participants": ["P1", "P3"], "test_participants": []}
    out = B.export(p, "all", tmp_path / "cross_extra", stride=STRIDE, progress=False, cross=True, calibration_data=smoke)
    b = B.load(out)
    assert b.meta["calibration"]["extra"]["participants"] == ["P1", "P2", "P3"]
    X, ok, normal, who, cal_part = _sensor_clips(p)
    train = feature_table(p)
    run_det = Detector.load(paths.detector_file(p["name"], "sensor"))
    parts = [run_det.decision_function(X[ok & cal_part]), run_det.decision_function(X[ok & normal & (who == "P2")])]
    for q in ("P1", "P3"):  # the run's recordings of them and the calibration dataset's (here: the same videos)
        refit = fit_without(p, "sensor", train, q)
        parts += [refit.decision_function(X[ok & normal & (who == q)])] * 2
    np.testing.assert_allclose(b.detectors["sensor"].calibration.pooled, np.sort(np.concatenate(parts)), rtol=1e-6)


def test_a_failure_that_never_happened_is_counted_as_a_normal_recording(bundle_dir, smoke, monkeypatch):
    """A recording with a failure kind but no onset (the simulator's planned failure that did not happen) has only
    normal frames: monitor-eval counts its alarms as false ones and it among the normal recordings, as the
    offline metrics do, never as an undetectable failure."""
    from madri_core.ingest import table
    from madri_core.live.evaluate import evaluate
    real = table.read_manifest
    m = real(smoke)
    gone = m[(m.participant == "P3") & (m.anomaly_type != "")].episode.iloc[0]

    def blanked(root):
        out = real(root)
        out.loc[out.episode == gone, "anomaly_onset_s"] = ""
        return out
    per0, summ0 = evaluate(bundle_dir, smoke, participants=["P3"], progress=False)
    monkeypatch.setattr(table, "read_manifest", blanked)
    per, summ = evaluate(bundle_dir, smoke, participants=["P3"], progress=False)
    row = per.set_index("episode").loc[gone]
    assert row.kind == "normal" and not row.detected and row.normal_min == pytest.approx(row.duration_s / 60)
    failures = lambda s: s[s.kind == "all failures"].videos.sum()  # noqa: E731
    assert failures(summ) == failures(summ0) - 1


def test_an_enrolled_operators_clips_take_their_p_values_on_the_map_and_monitor_eval_reports_both(
        bundle_dir, smoke, tmp_path, capsys):
    """`enrol` on P3's first normal recording writes the map (an anomalous recording is refused); the monitor
    with it scores as before and takes each p-value for the mapped score; `monitor-eval --enrol 1` leaves the
    enrolment recording out and reports the same recordings with and without enrolment. (The commands run
    in this process, through the CLI's own entry point.)"""
    from madri_core.cli import main
    from madri_core.live import enrol as E
    from madri_core.live.monitor import Decision, Monitor
    from madri_core.live.replay import replay
    f = tmp_path / "P3.json"
    assert main(["enrol", "--bundle", str(bundle_dir), "--data", str(smoke), "--episode", "p3_t01", "--out", str(f),
                 "--quiet"]) == 0
    assert "enrolled P3 for the all bundle on 1 recording(s)" in capsys.readouterr().out and f.is_file()
    assert f.with_suffix(".png").stat().st_size > 10_000  # the figure beside it
    assert main(["enrol", "--bundle", str(bundle_dir), "--data", str(smoke), "--episode", "p3_t02", "--out",
                 str(tmp_path / "bad.json"), "--quiet"]) == 2
    assert "p3_t02: labelled drop_cup; enrolment takes normal recordings only" in capsys.readouterr().err
    assert not (tmp_path / "bad.json").exists()
    b = B.load(bundle_dir)
    e = E.load(f, b)
    assert e.recordings == ["p3_t01"] and e.maps["all"]["clips"] >= E.MIN_CLIPS
    m = pd.read_csv(smoke / "manifest.csv", keep_default_na=False, dtype=str).set_index("episode").loc["p3_t03"]
    args = (smoke / m.video, smoke / m.bag, smoke / m.scene_graph)
    plain = [d for d in replay(Monitor(b, video_start_s=float(m.video_start_s)), *args)["outputs"] if isinstance(d, Decision)]
    enrolled = [d for d in replay(Monitor(b, video_start_s=float(m.video_start_s), enrolment=e), *args)["outputs"]
                if isinstance(d, Decision)]
    assert len(plain) == len(enrolled) > 5 and all(d.enrolled for d in enrolled) and not any(d.enrolled for d in plain)
    np.testing.assert_array_equal([d.score for d in enrolled], [d.score for d in plain])
    for d in enrolled:
        assert d.p_value == b.detectors[d.detector].pvalue(e.map(d.detector, [d.score]))[0]
    assert any(d.p_value != p.p_value for d, p in zip(enrolled, plain))
    # the registered model's input may name an enrolment per recording
    from madri_core.live.pyfunc import predict_recordings
    rows = pd.DataFrame({"video": [str(args[0])] * 2, "bag": [str(args[1])] * 2, "scene_graph": [str(args[2])] * 2,
                         "enrolment": ["", str(f)]})
    got = predict_recordings(b, rows)
    n = len(plain)
    assert list(got.enrolled) == [False] * n + [True] * n
    np.testing.assert_array_equal(got.p_value[n:], [d.p_value for d in enrolled])
    np.testing.assert_array_equal(got.p_value[:n], [d.p_value for d in plain])
    out = tmp_path / "eval"
    assert main(["monitor-eval", "--bundle", str(bundle_dir), "--data", str(smoke), "--participants", "P3", "--enrol",
                 "1", "--out", str(out), "--quiet"]) == 0
    printed = capsys.readouterr().out
    assert "each enrolled on their first 1 normal recording(s)" in printed and "exact paired test p =" in printed
    per = pd.read_csv(out / "recordings.csv", keep_default_na=False)
    per0 = pd.read_csv(out / "recordings_without_enrolment.csv", keep_default_na=False)
    assert sorted(per.episode) == sorted(per0.episode) == ["p3_t02", "p3_t03", "p3_t04"]
    assert (per.enrolled_share > 0).all() and (per0.enrolled_share == 0).all()
    again = E.load(out / "enrolments" / "P3.json", b)
    assert again.maps == e.maps and again.scores == e.scores  # the same recording, the same map
    assert (out / "enrolments" / "P3.png").exists()
    for name in ("summary.csv", "summary_without_enrolment.csv"):
        s = pd.read_csv(out / name)
        fa = s[s.kind == "false alarms"].value.iloc[0]
        p = per if name == "summary.csv" else per0
        assert p.false_alarms.sum() / p.normal_min.sum() == pytest.approx(fa)


def test_a_run_with_ft_from_takes_the_other_runs_backbone_without_training_and_extracts_its_features(
        sweep, run_params, monkeypatch):
    """The coverage experiment's arms (params/coverage_*.yaml) fit detectors on another dataset or split with the
    default run's backbone: `ft_from` copies it, trains nothing, scores action recognition on this run's
    participants, and extraction then gives the very features of the run it came from."""
    from madri_core import finetune as ft
    from madri_core import params as P
    from madri_core import paths
    from madri_core.pipeline import extract
    from madri_core.pipeline import finetune as stage
    assert sweep.returncode == 0, sweep.stderr[-2000:]
    p = P.with_overrides(run_params, {"name": "smoke_from", "ft_from": "smoke"})

    def no_training(*a, **k):
        raise AssertionError("ft_from must not fine-tune")
    monkeypatch.setattr(ft, "fit", no_training)
    res = stage.run(p, progress=False)
    assert paths.checkpoint("smoke_from").read_bytes() == paths.checkpoint("smoke").read_bytes()
    assert paths.grammar_file("smoke_from").exists() and res.counts["test_clips"] > 0 and res.counts["train_clips"] == 0
    assert 0.0 <= res.metrics["test_macro_f1_online"] <= 1.0 and res.best_epoch >= 1
    ours, theirs = extract.run(p, progress=False), extract.run(run_params, progress=False)
    assert theirs.reused and ours.reused and ours.cache == theirs.cache  # the same checkpoint bytes, clips, mode


def test_calibration_data_of_its_own_joins_the_calibration_scored_by_the_detector_as_it_is(
        sweep, run_params, smoke, tmp_path):
    """`export --calibration-data`: the normal recordings of another dataset join the calibration (more
    minutes for a stated rate), every participant's but the test participants', each clip scored by the
    run's detector as it is; a dataset with nothing but test participants is refused, naming it."""
    from madri_core import paths
    from madri_core.detectors import Detector
    from madri_core.pipeline.data import clip_table, validation_parts
    import shutil
    only_test = tmp_path / "only_p3"  # a dataset holding nothing but the test participant's recordings
    m = pd.read_csv(smoke / "manifest.csv", keep_default_na=False, dtype=str)
    m = m[m.participant == "P3"]
    for ep in m.episode:
        shutil.copytree(smoke / "episodes" / ep, only_test / "episodes" / ep)
    m.to_csv(only_test / "manifest.csv", index=False)
    shutil.copy(smoke / "dataset.json", only_test / "dataset.json")
    with pytest.raises(B.BundleError, match=r"only_p3: no normal recording of a participant outside the test"):
        B.export(run_params, "all", tmp_path / "none", stride=STRIDE, progress=False, calibration_data=only_test)
    out = B.export(run_params, "all", tmp_path / "extra", stride=STRIDE, progress=False, calibration_data=smoke)
    b = B.load(out)
    extra = b.meta["calibration"]["extra"]
    t = clip_table({**run_params, "clip_stride": STRIDE}, False)
    who = t.clips.participant.astype(str).to_numpy()
    normal = (t.clips.anomaly_type == "").to_numpy()
    mine = normal & (who != "P3")
    assert extra["participants"] == ["P1", "P2"] and extra["videos"] == t.clips.episode[mine].nunique()
    X = t.blocks["sensor"]
    ok = np.isfinite(X).all(1)
    det = Detector.load(paths.detector_file(run_params["name"], "sensor"))
    _, cal_part = validation_parts(t.clips, run_params)
    expected = np.concatenate([det.decision_function(X[ok & cal_part]), det.decision_function(X[ok & mine])])
    np.testing.assert_allclose(b.detectors["sensor"].calibration.pooled, np.sort(expected), rtol=1e-6)
    assert b.meta["calibration"]["minutes"] > extra["minutes"] > 0


def test_block_calibration_recalibrates_a_fused_detectors_blocks_on_one_half_and_the_rule_on_the_other(
        sweep, run_params, smoke, tmp_path):
    """`export --calibration-data --block-calibration`: of each person's normal recordings in the calibration
    dataset a seeded half re-calibrates every block of the fused detector (each block's calibration scores are
    then its scores on exactly those clips), the other half joins the alarm rule's calibration; the halves share
    no recording (asserted on the recording ids), every person lends to both where they have two recordings;
    without a calibration dataset it is refused."""
    from madri_core import paths
    from madri_core.detectors import Detector
    p = {**run_params, "test_participants": []}
    with pytest.raises(B.BundleError, match="give --calibration-data"):
        B.export(p, "phase_mass", tmp_path / "no", stride=STRIDE, progress=False, block_calibration=True)
    out = B.export(p, "phase_mass", tmp_path / "blocks", stride=STRIDE, progress=False, calibration_data=smoke,
                   block_calibration=True)
    b = B.load(out)
    ck, pre, backbone, grammar = B._run_front_end(p)
    cs = B._calibration_set(p, STRIDE, False, smoke, backbone, pre, grammar, False, block_calibration=True)
    eps = cs.clips.episode.astype(str)
    blocks_eps, rule_eps = set(eps[cs.split == "blocks"]), set(eps[cs.split != "blocks"])
    assert blocks_eps and rule_eps and not blocks_eps & rule_eps
    who = cs.clips.participant.astype(str)
    for person, g in cs.clips[cs.split != "val"].groupby(who[cs.split != "val"]):
        n = g.episode.nunique()
        assert (g.episode.isin(blocks_eps)).groupby(g.episode).first().sum() == n // 2, person
    d = b.detectors["phase_mass"]
    X = np.hstack([cs.blocks[k] for k in d.blocks])
    run_det = Detector.load(paths.detector_file(p["name"], "phase_mass"))
    before = {k: v.copy() for k, v in run_det.calibration_.items()}
    got = run_det.calibrate_blocks(X[cs.split == "blocks"])
    assert set(got) == set(before) and all(n > 0 for n in got.values())
    for k in before:  # the bundle's blocks carry exactly the re-calibration, not the run's own calibration rows
        np.testing.assert_allclose(d.detector.calibration_[k], run_det.calibration_[k], rtol=1e-6)
        assert len(d.detector.calibration_[k]) != len(before[k]) or not np.allclose(d.detector.calibration_[k], before[k])
    rule = cs.split != "blocks"
    stream = cs.clips.episode.to_numpy()[rule], cs.clips.end_s.to_numpy(float)[rule]  # scored as recordings
    np.testing.assert_allclose(d.calibration.pooled, np.sort(run_det.stream_scores(X[rule], *stream)), rtol=1e-6)
    assert b.meta["calibration"]["extra"]["blocks"]["videos"] == len(blocks_eps)
