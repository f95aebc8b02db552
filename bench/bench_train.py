"""Training speed: a fine-tuning epoch of the CPU-default backbone and a pixel-autoencoder epoch (the CPU
default and the paper's clip size), each in the default memory layout ("before") and in channels-last
("after", what the suite runs), measured in one run through the suite's own `finetune.fit` and
`PixelAEDetector.fit` on synthetic clips, the two layouts alternating. Also the final training loss of
each, to show the arithmetic is the same. Then one fine-tuning step (8 clips) by every path tried, measured
in one run beside eager channels-last: the default layout, `torch.compile` (inductor), bf16 autocast; with the
counted floor (the step's FLOPs, forward and backward, over this CPU's GEMM rate measured now) and the share
of the eager step spent in matrix products and convolutions (profiled): the most any fusion of the rest
could gain. Last, how the two cores are best used (`threads.csv`): the fine-tuning step and the pixel
autoencoder's step (8 clips each, CPU default) in one process on both cores, in one process on one core, and
two one-core processes side by side (what running two stages at once would give); throughput against the
first. `python bench/bench_train.py [--clips 96] [--repeats 2] [--no-step] [--no-threads]`; writes
results/bench/train.csv, train_step.csv and threads.csv."""
from __future__ import annotations

import argparse
import contextlib
import tempfile
import time
from pathlib import Path

import numpy as np
import torch
from common import machine, write_table

from madri_core import detectors, finetune as ft, params as P
from madri_core.models.swin import build_backbone

LAYOUTS = {"before (contiguous)": torch.contiguous_format, "after (channels_last)": torch.channels_last_3d}


def finetune_epoch(p: dict, clips: int, epochs: int) -> tuple[float, float]:
    """(seconds per epoch after the first, the last epoch's training loss) of `finetune.fit` on random clips."""
    g = torch.Generator().manual_seed(0)
    side = p["crop"] + 2 * p["ft_crop_jitter"]
    X = (torch.rand(clips, 3, p["frames_kept"], side, side, generator=g) * 4 - 2).half()
    V = X[: clips // 4]  # validation clips too carry the jitter margin (fit crops their centre)
    y = torch.randint(0, 7, (clips,), generator=g).numpy()
    stamps = []
    with tempfile.TemporaryDirectory() as d:
        out = ft.fit({**p, "ft_epochs": epochs, "ft_patience": epochs + 1}, X, y, V, y[: clips // 4],
                     Path(d), on_epoch=lambda ep, m: stamps.append(time.perf_counter()), progress=False)
    return float(np.median(np.diff(stamps))), out["state"]["history"][-1]["train_loss"]


def pixel_epoch(p: dict, clips: int, epochs: int) -> tuple[float, float]:
    g = torch.Generator().manual_seed(0)
    shape = (clips, 1, p["pixel_frames"], p["pixel_size"], p["pixel_size"])
    X = torch.randint(0, 256, shape, generator=g, dtype=torch.uint8)
    det = detectors.PixelAEDetector(p["pixel_channels"], p["pixel_lr"], epochs, p["pixel_batch_size"], epochs + 1,
                                    progress=False)
    t0 = time.perf_counter()
    det.fit(X, X_val=X[: max(2, clips // 4)])
    return (time.perf_counter() - t0) / epochs, det.history_["train_loss"][-1]


MATRIX_OPS = ("aten::mm", "aten::bmm", "aten::addmm", "aten::mkldnn_convolution", "aten::convolution_backward")
STEP_PATHS = {"eager fp32, channels-last (the suite's)": (torch.channels_last_3d, None, False),
              "eager fp32, contiguous": (torch.contiguous_format, None, False),
              "torch.compile (inductor), channels-last": (torch.channels_last_3d, "compile", False),
              "bf16 autocast, channels-last": (torch.channels_last_3d, None, True)}


def step_time(p: dict, path: str, steps: int) -> dict:
    """One path's training step on a fixed batch of 8 clips, under the suite's deterministic algorithms:
    first step (compilation included), then the median of `steps` after one more warm-up."""
    fmt, wrap, bf16 = STEP_PATHS[path]
    ft.CHANNELS_LAST = fmt
    torch.manual_seed(0)
    model, _ = build_backbone(p, 7)
    model.to(memory_format=fmt)
    opt = torch.optim.AdamW(model.parameters(), lr=p["ft_lr"])
    net = torch.compile(model, dynamic=False) if wrap == "compile" else model
    g = torch.Generator().manual_seed(0)
    x = (torch.rand(8, 3, p["frames_kept"], p["crop"], p["crop"], generator=g) * 4 - 2).half()
    y = torch.randint(0, 7, (8,), generator=g)
    ctx = (lambda: torch.autocast("cpu", torch.bfloat16)) if bf16 else contextlib.nullcontext
    with ft.deterministic(), ctx():
        t0 = time.perf_counter()
        ft.train_step(net, opt, x, y, None)
        first = time.perf_counter() - t0
        ft.train_step(net, opt, x, y, None)
        ts = []
        for _ in range(steps):
            t0 = time.perf_counter()
            ft.train_step(net, opt, x, y, None)
            ts.append(time.perf_counter() - t0)
        out = {"first_step_s": first, "s_per_step": float(np.median(ts))}
        if path.startswith("eager fp32, channels-last"):
            from torch.profiler import profile
            from torch.utils.flop_counter import FlopCounterMode
            with profile() as prof:
                ft.train_step(net, opt, x, y, None)
            ev = prof.key_averages()
            out["matrix_share"] = sum(e.self_cpu_time_total for e in ev if e.key in MATRIX_OPS) / \
                sum(e.self_cpu_time_total for e in ev)
            with FlopCounterMode(display=False) as fc:
                ft.train_step(net, opt, x, y, None)
            out["gflop_per_step"] = fc.get_total_flops() / 1e9
    ft.CHANNELS_LAST = torch.channels_last_3d
    return out


def steps_table(p: dict, steps: int) -> list[dict]:
    from bench_extract import gemm_rate
    rate = gemm_rate(torch.float32)
    print(f"GEMM rate here: fp32 {rate / 1e9:.1f} GFLOP/s", flush=True)
    got = {path: step_time(p, path, steps if "bf16" not in path else 1) for path in STEP_PATHS}  # bf16: emulated, slow
    ref = got["eager fp32, channels-last (the suite's)"]
    floor = ref["gflop_per_step"] * 1e9 / rate
    rows = []
    for path, r in got.items():
        rows.append({"training": "fine-tuning step", "config": "default, 8 clips", "path": path,
                     "s_per_step": r["s_per_step"], "s_per_clip": r["s_per_step"] / 8,
                     "x_reference": ref["s_per_step"] / r["s_per_step"], "first_step_s": r["first_step_s"],
                     "gflop_per_step": ref["gflop_per_step"], "gemm_gflops": rate / 1e9, "floor_s": floor,
                     "x_floor": r["s_per_step"] / floor,
                     "matrix_share": r.get("matrix_share", ""),
                     "max_x_if_rest_free": 1 / r["matrix_share"] if "matrix_share" in r else "", **machine()})
    return rows


def probe(kind: str, steps: int) -> float:
    """Median seconds per training step of `kind` (finetune | pixel), 8 CPU-default clips, in this process
    (its threads set by the caller's OMP_NUM_THREADS)."""
    p = P.load("params/default.yaml")
    torch.manual_seed(0)
    g = torch.Generator().manual_seed(0)
    if kind == "finetune":
        model, _ = build_backbone(p, 7)
        model.to(memory_format=torch.channels_last_3d)
        opt = torch.optim.AdamW(model.parameters(), lr=p["ft_lr"])
        x = (torch.rand(8, 3, p["frames_kept"], p["crop"], p["crop"], generator=g) * 4 - 2).half()
        y = torch.randint(0, 7, (8,), generator=g)
        step = lambda: ft.train_step(model, opt, x, y, None)  # noqa: E731
    else:
        net = detectors.PixelAEDetector._net(1, p["pixel_channels"])
        opt = torch.optim.AdamW(net.parameters(), lr=p["pixel_lr"])
        x = torch.rand(8, 1, p["pixel_frames"], p["pixel_size"], p["pixel_size"], generator=g)

        def step():
            loss = torch.nn.functional.l1_loss(net(x), x)
            opt.zero_grad()
            loss.backward()
            opt.step()
    ts = []
    with ft.deterministic():
        for i in range(steps + 2):
            t0 = time.perf_counter()
            step()
            if i >= 2:
                ts.append(time.perf_counter() - t0)
    return float(np.median(ts))


THREAD_CASES = {"one process, 2 threads": (1, 2), "one process, 1 thread": (1, 1),
                "two 1-thread processes side by side": (2, 1)}


def threads_table(steps: int) -> list[dict]:
    """Each case in fresh processes (the thread count is fixed when torch starts), the cases alternating twice."""
    import json
    import os
    import subprocess
    import sys
    got = {(k, c): [] for k in ("finetune", "pixel") for c in THREAD_CASES}
    for _ in range(2):
        for kind in ("finetune", "pixel"):
            for case, (procs, threads) in THREAD_CASES.items():
                env = {**os.environ, "OMP_NUM_THREADS": str(threads), "MKL_NUM_THREADS": str(threads)}
                cmd = [sys.executable, __file__, "--probe", kind, "--steps", str(steps)]
                ps = [subprocess.Popen(cmd, env=env, stdout=subprocess.PIPE, text=True) for _ in range(procs)]
                outs = [json.loads(q.communicate()[0].strip().splitlines()[-1]) for q in ps]
                got[(kind, case)].append(float(np.mean([o["s_per_step"] for o in outs])))
    rows = []
    for kind in ("finetune", "pixel"):
        ref = float(np.median(got[(kind, "one process, 2 threads")]))
        for case, (procs, threads) in THREAD_CASES.items():
            s = float(np.median(got[(kind, case)]))
            rows.append({"training": "fine-tuning step" if kind == "finetune" else "pixel autoencoder step",
                         "config": "default, 8 clips", "case": case, "processes": procs, "threads_each": threads,
                         "s_per_step_each": s, "throughput_x": procs * ref / s, **machine()})
            print(f"{rows[-1]['training']:24s} {case:38s} {s:.3f} s/step each, throughput {procs * ref / s:.2f}x",
                  flush=True)
    return rows


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__)
    ap.add_argument("--probe", choices=["finetune", "pixel"], help=argparse.SUPPRESS)  # one step timing, as JSON
    ap.add_argument("--no-threads", action="store_true", help="skip the thread table (~3 min)")
    ap.add_argument("--clips", type=int, default=96, help="training clips per epoch (CPU default)")
    ap.add_argument("--repeats", type=int, default=2, help="runs per layout, alternating; the median is kept")
    ap.add_argument("--steps", type=int, default=5, help="timed fine-tuning steps per path in the step table")
    ap.add_argument("--no-step", action="store_true", help="skip the step table (torch.compile takes ~1 min)")
    args = ap.parse_args(argv)
    if args.probe:
        import json
        print(json.dumps({"s_per_step": probe(args.probe, max(args.steps, 8))}))
        return
    default, base = P.load("params/default.yaml"), P.load("params/base.yaml")
    cases = [("fine-tuning", "default", lambda: finetune_epoch(default, args.clips, 3), args.clips),
             ("pixel autoencoder", "default", lambda: pixel_epoch(default, args.clips, 2), args.clips),
             ("pixel autoencoder", "paper size", lambda: pixel_epoch(base, 8, 1), 8)]
    rows = []
    for what, cfg, run, clips in cases:
        got = {name: [] for name in LAYOUTS}
        for _ in range(args.repeats):
            for name, fmt in LAYOUTS.items():
                ft.CHANNELS_LAST = detectors.CHANNELS_LAST = fmt  # the layout the suite's training uses
                got[name].append(run())
        ft.CHANNELS_LAST = detectors.CHANNELS_LAST = torch.channels_last_3d
        before = np.median([s for s, _ in got["before (contiguous)"]])
        for name, runs in got.items():
            s = float(np.median([s for s, _ in runs]))
            rows.append({"training": what, "config": cfg, "layout": name, "clips": clips, "s_per_epoch": s,
                         "s_per_clip": s / clips, "speedup": before / s, "train_loss": runs[-1][1]})
    write_table("train", [{**r, **machine()} for r in rows])
    if not args.no_step:
        write_table("train_step", steps_table(default, args.steps))
    if not args.no_threads:
        write_table("threads", threads_table(max(args.steps, 8)))


if __name__ == "__main__":
    main()
