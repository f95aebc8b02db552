"""The live monitor's speed and memory: decision latency, real-time factor and resident memory over a long
stream, at strides 8 and 16, on an exported bundle (default: `make ablation` then `make monitor`'s
bundle); and the paper-size backbone's (swin3d_t, 32x224x224) forward time with the stride it sustains.

The long stream loops one recording (frames decoded once, bag messages and scene-graph frames read once)
with its clock shifted each pass, fed as fast as the monitor takes it; real time is sustained when the
monitor's processing time stays below the stream's duration (real-time factor < 1).
`python bench/bench_monitor.py [--bundle DIR] [--data DIR] [--episode p4_t01] [--minutes 30]`;
writes results/bench/monitor.csv."""
from __future__ import annotations

import argparse
import math
import os
import time
from pathlib import Path

import numpy as np
import psutil
import torch
from common import machine, write_table

from madri_core import paths
from madri_core.live import bundle as B
from madri_core.live.monitor import Decision, Monitor
from madri_core.live.replay import bag_messages, bag_topics, episode_paths, find_video_start


def _recording(data: Path, episode: str):
    from madri_core.ingest.clips import iter_frames
    from madri_core.ingest.graphs import frame_matrices
    ep = episode_paths(data, episode)
    start = find_video_start(Path(ep["video"]))[0]
    frames, t0 = [], None
    for t, f in iter_frames(Path(ep["video"])):
        t0 = t if t0 is None else t0
        frames.append((t - t0, f.to_ndarray(format="rgb24")))
    topics = bag_topics(Path(ep["bag"]))
    msgs = [(t - start, it) for t, _, it in bag_messages(Path(ep["bag"]), topics, [])]
    sg_t, sg_m = frame_matrices(Path(ep["scene_graph"]))
    return frames, msgs, list(zip(sg_t, sg_m)), topics


def stream(b, rec, stride: int, minutes: float) -> dict:
    frames, msgs, graphs, topics = rec
    period = frames[-1][0] + 1 / 15
    start = 1.0e9
    m = Monitor(b, stride=stride, video_start_s=start, topics=topics)
    proc = psutil.Process(os.getpid())
    lat, rss, work = [], [], 0.0
    passes = max(1, math.ceil(minutes * 60 / period))
    for k in range(passes):
        off = k * period
        events = [(t + off, 0, it) for t, it in msgs] + [(t + off, 1, (t + off, mm)) for t, mm in graphs] + \
                 [(t + off, 2, (t + off, f)) for t, f in frames]
        events.sort(key=lambda e: (e[0], e[1]))
        t0 = time.perf_counter()
        for t, kind, it in events:
            if kind == 0:
                m.push_sensor(it[0], start + t, it[1])
            elif kind == 1:
                m.push_scene_graph_matrix(*it)
            else:
                lat += [d.latency_s for d in m.push_frame(*it) if isinstance(d, Decision)]
        work += time.perf_counter() - t0
        rss.append(proc.memory_info().rss / 2**20)
    video_s = passes * period
    half = len(rss) // 2
    return {"stride": stride, "stream_min": video_s / 60, "clips": len(lat), "latency_p50_ms": 1000 * np.median(lat),
            "latency_p95_ms": 1000 * np.quantile(lat, 0.95), "latency_max_ms": 1000 * max(lat),
            "realtime_factor": work / video_s, "rss_first_mib": rss[0], "rss_last_mib": rss[-1],
            "rss_growth_second_half_mib": rss[-1] - rss[half] if half else 0.0}


def paper_backbone(data: Path, episode: str) -> dict:
    """swin3d_t at 32x224x224 (random weights: the speed does not depend on them): s per clip for the
    forward pass as the monitor runs it, features and logits (fp32; bf16 and bf16 + SDPA window attention
    where bf16 is native; OpenVINO where installed, converted first) and for preprocessing one clip."""
    import copy

    from bench_extract import bf16_emulated, gemm_rate

    from madri_core import features as fx
    from madri_core import params as P
    from madri_core.ingest.clips import iter_frames
    from madri_core.ingest.preprocess import Preprocess
    from madri_core.models.fast_attention import use_sdpa
    from madri_core.models.swin import build_backbone, features_and_logits
    p = P.load("base.yaml")
    model, _ = build_backbone({**p, "weights": ""}, 7)
    model.eval()
    frames = []
    for _, f in iter_frames(Path(episode_paths(data, episode)["video"])):
        frames.append(f.to_ndarray(format="rgb24"))
        if len(frames) == 32:
            break
    pre = Preprocess.from_params(p)
    t0 = time.perf_counter()
    x = pre(np.stack(frames))[None]
    t_pre = time.perf_counter() - t0
    out = {}
    emulated = bf16_emulated({"fp32": gemm_rate(torch.float32), "bf16": gemm_rate(torch.bfloat16, n=512, repeats=2)})
    modes = ["fp32"] + ([] if emulated else ["bf16", "bf16+sdpa"]) + (["openvino"] if fx.openvino_available() else [])
    for mode in modes:
        if mode == "openvino":  # the monitor's path for a bundle exported with extract_mode: openvino
            run = fx.runner(model, "openvino", logits=True)
            run(x)
            t0 = time.perf_counter()
            for _ in range(2):
                run(x)
            out[mode] = (time.perf_counter() - t0) / 2
            continue
        net = use_sdpa(copy.deepcopy(model)).eval() if "sdpa" in mode else model
        with torch.inference_mode(), torch.autocast("cpu", dtype=torch.bfloat16, enabled=mode.startswith("bf16")):
            features_and_logits(net, x)
            t0 = time.perf_counter()
            for _ in range(2):
                features_and_logits(net, x)
        out[mode] = (time.perf_counter() - t0) / 2
    best = min(out, key=out.get)
    per_clip = out[best] + t_pre
    if emulated:
        print("bf16 runs emulated here: the paper-size bf16 modes are skipped", flush=True)
    print("paper size: " + ", ".join(f"{m} {v:.2f} s" for m, v in out.items()) + f" a clip; preprocessing {t_pre:.3f} s; "
          f"the fastest ({best}) sustains a stride of {math.ceil(per_clip * 15)} frames", flush=True)
    return {"stride": "paper " + ", ".join(f"{m} {v:.2f}" for m, v in out.items()) + f" s/clip; preprocess {t_pre:.3f}",
            "clips": 0, "latency_p50_ms": 1000 * per_clip, "sustained_stride_frames": math.ceil(per_clip * 15),
            "realtime_factor": per_clip / (16 / 15)}


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__)
    ap.add_argument("--bundle", default=str(paths.bundle_dir("default", "all")))
    ap.add_argument("--data", default="data/sim_default_seed0")
    ap.add_argument("--episode", default="p4_t01", help="a normal recording of a test participant")
    ap.add_argument("--minutes", type=float, default=30.0)
    ap.add_argument("--strides", type=int, nargs="+", default=[8, 16])
    ap.add_argument("--no-paper", action="store_true", help="skip the paper-size backbone")
    args = ap.parse_args(argv)
    b = B.load(args.bundle)
    rec = _recording(Path(args.data), args.episode)
    rows = [{**stream(b, rec, s, args.minutes), "bundle": b.model, **machine()} for s in args.strides]
    if not args.no_paper:
        rows.append({**paper_backbone(Path(args.data), args.episode), **machine()})
    write_table("monitor", rows)


if __name__ == "__main__":
    main()
