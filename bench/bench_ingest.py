"""Ingestion throughput against the backbone: decode + preprocess per clip at the paper's and the CPU
configuration, "before" (the resize on the channels-last view of the frames), "after" (the frames laid out C H W first: what
the suite runs) and after + FFmpeg's frame threading (`clips.THREAD_TYPE = "AUTO"`, not the default), measured
alternately in one run; the backbone's forward pass on the same clips; extraction end to end (`features.extract`) with decoding in
line and decoded ahead in a background thread (`features.PREFETCH`); sensor and scene-graph block rates.
`python bench/bench_ingest.py [--data DIR] [--recordings N] [--repeats 2]`; writes results/bench/ingest.csv."""
from __future__ import annotations

import argparse
import time
from pathlib import Path

import numpy as np
import torch
from common import machine, timeit, write_table

from madri_core import features as fx
from madri_core import params as P
from madri_core.ingest import clips as video
from madri_core.ingest import preprocess
from madri_core.ingest import table as tables
from madri_core.ingest.clips import load_clip_frames
from madri_core.ingest.graphs import frame_matrices, graph_block
from madri_core.ingest.preprocess import Preprocess
from madri_core.ingest.sensors import read_streams, sensor_block
from madri_core.models.swin import build_backbone, features

PATHS = {"before (channels-last resize)": ("SLICE", False),
         "after (C H W resize: the suite's)": ("SLICE", True),
         "C H W resize + FFmpeg frame threads": ("AUTO", True)}


def ingest(t, pre: Preprocess) -> tuple[float, float, list]:
    """(decode + RGB s per clip, preprocess s per clip, two preprocessed clips) over the table's clips."""
    n, t_pre, batch = 0, 0.0, []
    t0 = time.perf_counter()
    keep = pre.keep(t.blocks["frames"].shape[1])  # as extraction does: RGB only for the kept frames
    for v, idx in t.clips.groupby("video", sort=False).indices.items():
        for clip in load_clip_frames(Path(v), [t.blocks["frames"][i][keep] for i in idx]):
            t1 = time.perf_counter()
            x = pre(clip)
            t_pre += time.perf_counter() - t1
            n += 1
            if len(batch) < 2:
                batch.append(x)
    total = time.perf_counter() - t0
    return (total - t_pre) / n, t_pre / n, batch


def set_path(name: str) -> None:
    video.THREAD_TYPE, preprocess.CHW_RESIZE = PATHS[name]


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__)
    ap.add_argument("--data", default="data/sim_default_seed0")
    ap.add_argument("--recordings", type=int, default=6)
    ap.add_argument("--repeats", type=int, default=2, help="runs per path, alternating; the median is kept")
    args = ap.parse_args(argv)
    root = Path(args.data).resolve()
    rows = []
    for cfg_name in ("base.yaml", "default.yaml"):
        p = P.load(cfg_name)
        t = tables.build(root, p, progress=False)
        eps = sorted(t.clips.episode.unique())[: args.recordings]
        t = t.subset(t.clips.episode.isin(eps).to_numpy())
        pre = Preprocess.from_params(p)
        got = {name: [] for name in PATHS}
        for _ in range(args.repeats):
            for name in PATHS:
                set_path(name)
                got[name].append(ingest(t, pre))
        model, _ = build_backbone(p, 7)
        model.eval()
        xb = torch.stack(got[name][0][2])
        set_path("after (C H W resize: the suite's)")
        with torch.inference_mode():
            fwd = timeit(lambda: features(model, xb), repeats=2) / len(xb)
        before = None
        for name, runs in got.items():
            dec, prep = float(np.median([r[0] for r in runs])), float(np.median([r[1] for r in runs]))
            before = before or dec + prep
            rows.append({"config": f"{p['backbone']} {p['frames_kept']}x{p['crop']}x{p['crop']}", "path": name,
                         "clips": len(t), "decode_s_per_clip": dec, "preprocess_s_per_clip": prep,
                         "decode_preprocess_s_per_clip": dec + prep, "clips_per_s": 1 / (dec + prep),
                         "x_before": before / (dec + prep), "backbone_fp32_s_per_clip": fwd,
                         "backbone_over_ingest": fwd / (dec + prep), **machine()})
        if cfg_name == "default.yaml":  # extraction end to end, the CPU default's batch, in line vs decoded ahead
            ends = {False: [], True: []}
            for _ in range(args.repeats):
                for on in ends:
                    fx.PREFETCH = on
                    ends[on].append(fx.extract(model, t, pre, p["extract_batch"], "fp32", progress=False)[1])
            ref = float(np.median([r["s_per_clip_total"] for r in ends[False]]))
            for on, runs in ends.items():
                total = float(np.median([r["s_per_clip_total"] for r in runs]))
                rows.append({"config": f"extraction end to end, {p['backbone']} batch {p['extract_batch']}",
                             "path": "decoded ahead (background thread)" if on else "decoded in line",
                             "clips": len(t), "decode_preprocess_s_per_clip": total,
                             "clips_per_s": 1 / total, "x_before": ref / total,
                             "backbone_fp32_s_per_clip": float(np.median([r["s_per_clip_model"] for r in runs])),
                             **machine()})
    # sensor and scene-graph blocks (the default dataset's bags and sidecars)
    m = tables.read_manifest(root).head(args.recordings)
    p = P.load("default.yaml")
    n, t_sensor, t_graph = 0, 0.0, 0.0
    for _, row in m.iterrows():
        t0 = time.perf_counter()
        streams = read_streams(root / row["bag"], p["sensor_channels"])
        start = float(row["video_start_s"])
        starts = np.arange(0, float(row["duration_s"]) - 2.2, 32 / 15)
        for s in starts:
            sensor_block(streams, start + s, start + s + 32 / 15, p["sensor_bins"], p["sensor_max_gap_s"])
        t_sensor += time.perf_counter() - t0
        t0 = time.perf_counter()
        tg, mg = frame_matrices(root / row["scene_graph"])
        for s in starts:
            graph_block(tg, mg, s, s + 32 / 15)
        t_graph += time.perf_counter() - t0
        n += len(starts)
    rows.append({"config": "sensor block (72) incl. bag read", "clips": n, "decode_preprocess_s_per_clip": t_sensor / n,
                 "clips_per_s": n / t_sensor})
    rows.append({"config": "scene-graph block (962) incl. JSON read", "clips": n,
                 "decode_preprocess_s_per_clip": t_graph / n, "clips_per_s": n / t_graph})
    write_table("ingest", rows)


if __name__ == "__main__":
    main()
