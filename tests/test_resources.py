"""Bounded resources: what a step holds grows with its input only where it must, is checked against the free
memory before it is allocated, and an input too large stops with an error naming the file (exit 5) before
anything is read. bench/bench_resources.py measures the peaks on a 30-minute recording and a 10^7-message bag."""
import numpy as np
import pytest
import torch
import yaml

from madri_core import cli, resources
from madri_core import params as P
from madri_core.finetune import clip_tensors
from madri_core.ingest import sensors
from madri_core.ingest import table as tables
from madri_core.ingest.preprocess import Preprocess
from madri_core.ingest.sensors import read_streams, sensor_block

from .bags import write_bag
from .test_ingest_sensors import ARM, DEFAULT, GRIP, T0, ramp


def _bag(tmp_path, n=300):
    t, v = ramp(100, n / 100, 7)
    tg, vg = ramp(30, n / 100, 2)
    return write_bag(tmp_path / "b", {ARM: ("joint_state", t, v, "effort"), GRIP: ("joint_state", tg, vg, "position")})


def test_the_memory_limit_is_the_least_of_what_the_machine_and_the_user_say(monkeypatch):
    monkeypatch.delenv("MADRI_MEMORY_LIMIT", raising=False)
    free, source = resources.available_memory()
    assert free > 0 and source
    monkeypatch.setenv("MADRI_MEMORY_LIMIT", "64M")
    assert resources.available_memory() == (64 * 2 ** 20, "MADRI_MEMORY_LIMIT")
    monkeypatch.setenv("MADRI_MEMORY_LIMIT", "1.5GiB")
    assert resources.available_memory()[0] <= int(1.5 * 2 ** 30)
    monkeypatch.setenv("MADRI_MEMORY_LIMIT", "lots")
    with pytest.raises(resources.ResourceError, match="MADRI_MEMORY_LIMIT='lots' is not a size"):
        resources.available_memory()


def test_a_bag_too_large_for_the_memory_is_refused_before_its_messages_are_read(tmp_path, monkeypatch):
    bag = _bag(tmp_path)
    read = []
    real = sensors.AnyReader.deserialize
    monkeypatch.setattr(sensors.AnyReader, "deserialize", lambda self, raw, t: read.append(t) or real(self, raw, t))
    streams = read_streams(bag, DEFAULT)
    n_messages = len(read)
    assert n_messages > 300
    # the arrays it needs: (stamp + effort[7]) and (stamp + position[2]), twice over for the sort's copies
    need = 2 * 300 * (7 + 2) * 8 + 2 * 90 * (2 + 2) * 8
    monkeypatch.setenv("MADRI_MEMORY_LIMIT", str(int(need / resources.SHARE) + 64))
    again = read_streams(bag, DEFAULT)  # just fits
    for a, b in zip(streams, again):
        assert np.array_equal(a.stamps, b.stamps) and np.array_equal(a.values, b.values)
    read.clear()
    monkeypatch.setenv("MADRI_MEMORY_LIMIT", str(int(need / resources.SHARE) - 64))
    with pytest.raises(resources.ResourceError) as e:
        read_streams(bag, DEFAULT)
    msg = str(e.value)
    assert msg.startswith(f"{bag}: reading ") and "300 messages on /franka_state_controller/joint_states" in msg
    assert "MADRI_MEMORY_LIMIT" in msg and "nothing was read" in msg
    assert len(read) == 2  # only each topic's first message, for its width


def test_more_messages_than_the_bags_index_counts_are_all_kept(tmp_path):
    bag = _bag(tmp_path)
    full = read_streams(bag, DEFAULT)
    meta = bag / "metadata.yaml"
    doc = yaml.safe_load(meta.read_text())
    for topic in doc["rosbag2_bagfile_information"]["topics_with_message_count"]:
        topic["message_count"] = 7  # a stale index: the arrays must grow
    meta.write_text(yaml.safe_dump(doc))
    grown = read_streams(bag, DEFAULT)
    for a, b in zip(full, grown):
        assert len(b.stamps) == len(a.stamps) > 7
        assert np.array_equal(a.stamps, b.stamps) and np.array_equal(a.values, b.values)


def _carry_reference(s, t0, t1, bins, max_gap_s):
    """sensor_block's rule 4 written the slow way: scan everything before the bin for the last valid sample."""
    edges = np.linspace(t0, t1, bins + 1)
    out = np.full((bins, s.values.shape[1]), np.nan)
    for b in range(bins):
        inside = (s.stamps >= edges[b]) & (s.stamps < edges[b + 1])
        for c in range(s.values.shape[1]):
            seg = s.values[inside, c]
            seg = seg[~np.isnan(seg)]
            if len(seg):
                out[b, c] = seg.max()
                continue
            before = np.flatnonzero((s.stamps < edges[b + 1]) & ~np.isnan(s.values[:, c]))
            if len(before) and edges[b + 1] - s.stamps[before[-1]] <= max_gap_s:
                out[b, c] = s.values[before[-1], c]
    return out.reshape(-1).astype(np.float32)


def test_carrying_a_value_across_a_gap_looks_back_only_max_gap_s_and_agrees_with_a_full_scan():
    rng = np.random.default_rng(3)
    t = T0 + np.cumsum(rng.exponential(0.05, 2000))
    v = rng.normal(size=(2000, 3))
    v[rng.random(v.shape) < 0.3] = np.nan
    for lo, hi in ((200, 260), (900, 1000), (1500, 1507)):  # dropouts of every length
        v[lo:hi] = np.nan
    s = sensors.Stream("/x", "effort", t, v)
    for k, start in enumerate(np.arange(t[0] - 0.3, t[-1], 0.8)):
        gap = (0.05, 0.3, 1.0)[k % 3]
        got, _ = sensor_block([s], start, start + 0.8, bins=4, max_gap_s=gap)
        np.testing.assert_array_equal(got, _carry_reference(s, start, start + 0.8, 4, gap))


def test_clip_tensors_are_checked_before_decoding_and_uint8_pixels_equal_the_rounded_float16(smoke, monkeypatch):
    from madri_core import finetune
    p = P.load("smoke.yaml")
    t = tables.load(smoke, p, progress=False)
    t = t.subset(t.clips.episode.isin(sorted(t.clips.episode.unique())[:2]).to_numpy())
    pre = Preprocess(32, 32, 8, grayscale=True, normalize=False)
    half = clip_tensors(t, pre, progress=False)
    assert half.dtype == torch.float16 and half.shape == (len(t), 1, 8, 32, 32)
    pixels = clip_tensors(t, pre, progress=False, dtype=torch.uint8)
    assert pixels.dtype == torch.uint8
    assert torch.equal(pixels, (half.float() * 255).round().to(torch.uint8))  # what the pixel baseline trained on
    decoded = []
    real = finetune.load_clip_frames
    monkeypatch.setattr(finetune, "load_clip_frames", lambda *a: decoded.append(a) or real(*a))
    monkeypatch.setenv("MADRI_MEMORY_LIMIT", str(len(t) * 8 * 32 * 32 * 2))  # below need / SHARE
    with pytest.raises(resources.ResourceError, match=rf"holding {len(t)} clips of 1x8x32x32.*nothing was read"):
        clip_tensors(t, pre, progress=False)
    assert decoded == []


def test_a_scene_graph_file_too_large_for_the_memory_is_refused_naming_it(tmp_path, monkeypatch):
    import json
    import re

    from madri_core.ingest.graphs import JSON_PARSE_FACTOR, frame_matrices
    f = tmp_path / "sg.json"
    frames = [{"frame": i, "t_s": i / 15, "triplets": [["person", "holding", "cup/glass/bottle", 0.9]]} for i in range(200)]
    f.write_text(json.dumps({"format": "madri-scene-graph/1", "fps": 15, "frames": frames}))
    t, m = frame_matrices(f)
    assert m.shape[0] == 200 and m.max() == np.float32(0.9)
    dense = m.nbytes  # the matrices it allocates, more than the parse needs here
    assert dense > JSON_PARSE_FACTOR * f.stat().st_size
    monkeypatch.setenv("MADRI_MEMORY_LIMIT", str(int(dense / resources.SHARE) - 64))
    with pytest.raises(resources.ResourceError, match=rf"^{re.escape(str(f))}: holding the 200 frames' 37 x 26 matrices needs"):
        frame_matrices(f)
    monkeypatch.setenv("MADRI_MEMORY_LIMIT", str(int(JSON_PARSE_FACTOR * f.stat().st_size / resources.SHARE) - 64))
    with pytest.raises(resources.ResourceError, match=rf"^{re.escape(str(f))}: parsing the scene-graph file needs"):
        frame_matrices(f)


def test_prepare_stops_with_exit_5_naming_the_bag_and_writes_no_cache(smoke, tmp_path, monkeypatch, capsys):
    monkeypatch.setenv("MADRI_RESULTS", str(tmp_path / "results"))
    monkeypatch.setenv("MADRI_MEMORY_LIMIT", "2K")
    rc = cli.main(["prepare", "--params", "smoke.yaml", "--data", str(smoke), "--quiet"])
    err = capsys.readouterr().err
    assert rc == 5, err
    assert err.startswith("madri prepare: error: ") and "robot_bag: reading " in err and "of memory" in err
    cache = tmp_path / "results" / "cache"
    assert not cache.exists() or not [f for f in cache.rglob("*") if f.is_file()]  # nothing half-built kept
    monkeypatch.delenv("MADRI_MEMORY_LIMIT")
    assert cli.main(["prepare", "--params", "smoke.yaml", "--data", str(smoke), "--quiet"]) in (0, 1)
    assert [f for f in cache.rglob("*") if f.is_file()]  # the same command, with the memory there, builds it
