"""Ingestion throughput against the backbone: decode + preprocess clips/s at the paper's and the CPU
configuration, the backbone's forward pass on the same clips, sensor and scene-graph block rates.
`python bench/bench_ingest.py [--data DIR] [--recordings N]`; writes results/bench/ingest.csv."""
from __future__ import annotations

import argparse
import time
from pathlib import Path

import numpy as np
import torch
from common import machine, timeit, write_table

from madri_core import params as P
from madri_core.ingest import table as tables
from madri_core.ingest.clips import load_clip_frames
from madri_core.ingest.graphs import frame_matrices, graph_block
from madri_core.ingest.preprocess import Preprocess
from madri_core.ingest.sensors import read_streams, sensor_block
from madri_core.models.swin import build_backbone, features


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__)
    ap.add_argument("--data", default="data/sim_default_seed0")
    ap.add_argument("--recordings", type=int, default=6)
    args = ap.parse_args(argv)
    root = Path(args.data).resolve()
    rows = []
    for cfg_name in ("base.yaml", "default.yaml"):
        p = P.load(cfg_name)
        t = tables.build(root, p, progress=False)
        eps = sorted(t.clips.episode.unique())[: args.recordings]
        t = t.subset(t.clips.episode.isin(eps).to_numpy())
        pre = Preprocess.from_params(p)
        t0, n, batch = time.perf_counter(), 0, []
        for video, idx in t.clips.groupby("video", sort=False).indices.items():
            keep = pre.keep(t.blocks["frames"].shape[1])  # as extraction does: RGB only for the kept frames
            for clip in load_clip_frames(Path(video), [t.blocks["frames"][i][keep] for i in idx]):
                x = pre(clip)
                n += 1
                if len(batch) < 2:
                    batch.append(x)
        decode = (time.perf_counter() - t0) / n
        model, _ = build_backbone(p, 7)
        model.eval()
        xb = torch.stack(batch)
        with torch.inference_mode():
            fwd = timeit(lambda: features(model, xb), repeats=2) / len(xb)
        rows.append({"config": f"{p['backbone']} {p['frames_kept']}x{p['crop']}x{p['crop']}", "clips": n,
                     "decode_preprocess_s_per_clip": decode, "clips_per_s": 1 / decode,
                     "backbone_fp32_s_per_clip": fwd, "backbone_over_ingest": fwd / decode, **machine()})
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
