"""Kill it anywhere and lose nothing: each long step is SIGKILLed (with its whole process group) a seeded
random moment into its work, re-run, and its outputs compared with an uninterrupted run's - the session's
smoke dataset and smoke sweep. `MADRI_KILL_SEEDS=0,1,2,...` runs more kills (the default is one per step)."""
import filecmp
import os
import subprocess
import sys

import numpy as np
import pandas as pd
import pytest
import torch

from madri_core import finetune as ft
from madri_core import paths
from madri_core.ingest.contract import ARM_TOPIC, FRANKA_STATE_TOPIC, GRIPPER_TOPIC

from .bags import read_field
from .killer import kill_after

pytestmark = pytest.mark.e2e
CLI = [sys.executable, "-m", "madri_core"]
SEEDS = [int(s) for s in os.environ.get("MADRI_KILL_SEEDS", "0").split(",")]


@pytest.mark.parametrize("seed", SEEDS)
def test_a_killed_generation_resumes_into_the_same_dataset(smoke, tmp_path, seed):
    out = tmp_path / "smoke"
    partial = tmp_path / "smoke.partial"
    cmd = CLI + ["simulate", "--profile", "smoke", "--seed", "0", "--out", str(out), "--workers", "2", "--quiet"]
    k = kill_after(cmd, when=lambda _: any(partial.glob("episodes/*/info.json")), delay=(0.0, 8.0), seed=seed)
    assert k.killed, f"finished before the kill ({k.after_s:.1f} s)"
    assert not out.exists() and partial.exists()
    done = {p.parent.name: p.stat().st_mtime_ns for p in partial.glob("episodes/*/info.json")}
    r = subprocess.run(cmd, capture_output=True, text=True)
    assert r.returncode == 0, r.stderr[-2000:]
    assert not partial.exists() and not list(out.glob("episodes/.*"))  # no half-written episode left behind
    assert {e: (out / "episodes" / e / "info.json").stat().st_mtime_ns for e in done} == done  # kept, not redone
    assert filecmp.cmp(out / "manifest.csv", smoke / "manifest.csv", shallow=False)
    for ep in pd.read_csv(smoke / "manifest.csv").episode:
        a, b = out / "episodes" / ep, smoke / "episodes" / ep
        for name in ("labels.csv", "scene_graph.json", "scene_graph_clean.json", "sim_state.csv"):
            assert filecmp.cmp(a / name, b / name, shallow=False), (ep, name)
        for topic, field in ((ARM_TOPIC, "effort"), (GRIPPER_TOPIC, "position"), (FRANKA_STATE_TOPIC, "tau_J")):
            (ta, va), (tb, vb) = read_field(a / "robot_bag", topic, field), read_field(b / "robot_bag", topic, field)
            assert np.array_equal(ta, tb) and np.array_equal(va, vb), (ep, topic)


@pytest.mark.parametrize("seed", SEEDS)
def test_a_killed_prepare_leaves_no_cache_and_the_rerun_builds_the_same_table(smoke, tmp_path, seed):
    env = {**os.environ, "MADRI_RESULTS": str(tmp_path / "results")}
    cmd = CLI + ["prepare", "--params", "smoke.yaml", "--data", str(smoke)]
    cache = tmp_path / "results" / "cache" / "clip_table"
    k = kill_after(cmd, env, when=lambda out: "clip table:" in out, delay=(0.0, 3.0), seed=seed)
    assert k.killed
    assert not list(cache.glob("*/done"))  # a cache only exists complete
    r = subprocess.run(cmd + ["--quiet"], capture_output=True, text=True, env=env)
    ref = subprocess.run(cmd + ["--quiet", "--out-of-cache"], capture_output=True, text=True, env=env)
    assert r.returncode == 0 and r.stdout == ref.stdout, r.stderr[-2000:]
    (built,) = [d for d in cache.iterdir() if not d.name.startswith(".")]
    assert (built / "done").exists() and len(pd.read_parquet(built / "clips.parquet"))


def _state(path):
    return ft.load_checkpoint(path)["model"]


@pytest.mark.parametrize("seed", SEEDS)
def test_a_sweep_killed_in_fine_tuning_and_in_its_detectors_ends_as_if_never_killed(sweep, smoke, tmp_path, seed):
    """A fresh results folder; the sweep is killed once its first epoch is saved (mid fine-tuning), again
    while its detectors run (extraction done), then runs to the end: the fine-tuned weights, the features,
    every score and metric equal the uninterrupted smoke sweep's."""
    assert sweep.returncode == 0, sweep.stderr[-2000:]
    models = ["vision+sensor", "torque_rule"]
    f = tmp_path / "smoke_kill.yaml"
    f.write_text(f"extends: smoke.yaml\nmodels: [{', '.join(models)}]\n")
    results = tmp_path / "results"
    env = {**os.environ, "MADRI_RESULTS": str(results)}
    cmd = CLI + ["ablate", "--params", str(f), "--data", str(smoke)]
    last = results / "smoke_kill" / "finetune" / "last.pt"
    k1 = kill_after(cmd, env, when=lambda _: last.exists(), delay=(0.0, 4.0), seed=seed)
    assert k1.killed and "finished finetune" not in k1.output
    k2 = kill_after(cmd, env, when=lambda out: "finished extract" in out, delay=(0.5, 6.0), seed=seed + 1000)
    assert k2.killed and "compare" not in k2.output, k2.output[-2000:]
    nb = (results / "smoke_kill" / "01_finetune_action_recognition.ipynb").read_text()
    assert "resuming from" in nb  # the second run went on from the saved epoch
    r = subprocess.run(cmd, capture_output=True, text=True, env=env)
    assert r.returncode == 0, r.stdout[-2000:] + r.stderr[-2000:]
    assert "took over the lock of pid" in r.stderr  # the killed run's lock record, noticed and replaced
    a, b = _state(results / "smoke_kill" / "finetune" / "best.pt"), _state(paths.checkpoint("smoke"))
    assert a.keys() == b.keys() and all(torch.equal(a[k], b[k]) for k in a)
    (feat,) = (results / "cache" / "features").glob("*.npz")  # one extraction, complete (no shard, no temp file)
    mine = np.load(feat)
    same_clips = [np.load(g) for g in paths.cache_dir("features").glob("*.npz")]
    same_clips = [g for g in same_clips if np.array_equal(g["clip_id"], mine["clip_id"])]
    assert any(np.array_equal(g["features"], mine["features"]) for g in same_clips)

    def here(path):  # the same artefact under this run's results folder
        return results / path.relative_to(paths.results_dir())
    for m in models:
        pd.testing.assert_frame_equal(pd.read_parquet(here(paths.scores_file("smoke_kill", m))),
                                      pd.read_parquet(paths.scores_file("smoke", m)))
    got = pd.read_csv(here(paths.metrics_csv("smoke_kill")))
    want = pd.read_csv(paths.metrics_csv("smoke"))
    pd.testing.assert_frame_equal(got.reset_index(drop=True), want[want.model.isin(models)].reset_index(drop=True))
    timings = pd.read_csv(here(paths.timings_csv("smoke_kill")))
    assert list(timings.status) == ["FINISHED"] * 5
