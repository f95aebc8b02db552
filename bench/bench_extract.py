"""Seconds per clip for feature extraction (the backbone's forward pass, head removed) at the paper's
configuration (swin3d_t, 32x224x224) and at the CPU default, per inference mode and batch size.
OpenVINO (its PyTorch frontend, fp32) is measured when installed; `x_eager_fp32` is the speed-up over eager fp32
in the same run; `first_call_s` includes OpenVINO's conversion and compilation; `floor_s` is the counted FLOPs over
this CPU's GEMM rate measured at the start of the run (`gemm_gflops`, fp32 or bf16 as the mode computes).
`python bench/bench_extract.py [--configs default.yaml] [--compile] [--batch 1 4] [--modes sdpa openvino]`; writes
results/bench/extract.csv (the rows of configs not measured this time are kept)."""
from __future__ import annotations

import argparse
import time

import torch
from common import machine, timeit, write_table

from madri_core import features as fx
from madri_core import params as P
from madri_core.models.swin import build_backbone

CLIP_S = 32 / 15  # seconds of video in a clip


def gemm_rate(dtype: torch.dtype, n: int = 2048, repeats: int = 5) -> float:
    """This CPU's matrix-multiply throughput (FLOP/s) on torch's threads, measured now: the floor's denominator.
    bf16 on a CPU without AVX512-BF16 / AMX runs emulated, and its rate shows it (0.3 GFLOP/s against fp32's
    ~110 on the AVX2 development machine: hence the small matrix for bf16)."""
    a, b = torch.randn(n, n, dtype=dtype), torch.randn(n, n, dtype=dtype)
    return 2 * n ** 3 / timeit(lambda: a @ b, repeats=repeats, warmup=1)


def bf16_emulated(rates: dict) -> bool:
    """Whether bf16 runs emulated here (no AVX512-BF16 / AMX): its measured rate under a quarter of fp32's."""
    return rates["bf16"] < rates["fp32"] / 4


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__)
    ap.add_argument("--configs", nargs="+", default=["default.yaml", "base.yaml"])
    ap.add_argument("--batch", nargs="+", type=int, default=[1, 4])
    ap.add_argument("--compile", action="store_true", help="also torch.compile (minutes to compile at paper size)")
    ap.add_argument("--modes", nargs="+", help="only these inference modes (fp32 first: the reference)")
    args = ap.parse_args(argv)
    modes = ["fp32", "bf16", "sdpa", "bf16+sdpa"] + (["compile", "bf16+compile"] if args.compile else []) + \
        (["openvino"] if fx.openvino_available() else [])
    if args.modes:
        modes = ["fp32"] + [m for m in args.modes if m != "fp32"]
    rates = {"fp32": gemm_rate(torch.float32)}
    if any("bf16" in m for m in modes):
        rates["bf16"] = gemm_rate(torch.bfloat16, n=512, repeats=2)
    print("GEMM rate here: " + ", ".join(f"{k} {v / 1e9:.1f} GFLOP/s" for k, v in rates.items()), flush=True)
    if not args.modes and "bf16" in rates and bf16_emulated(rates):
        # emulated bf16 (no AVX512-BF16 / AMX): a paper-size clip would take minutes per mode; named modes still run
        skipped = [m for m in modes if "bf16" in m]
        modes = [m for m in modes if "bf16" not in m]
        print(f"bf16 runs emulated here ({rates['bf16'] / 1e9:.1f} against fp32's {rates['fp32'] / 1e9:.1f} GFLOP/s): "
              f"skipping {', '.join(skipped)} (name them with --modes to measure them anyway)", flush=True)
    rows = []
    for cfg in args.configs:
        p = P.load(cfg)
        torch.manual_seed(0)
        model, _ = build_backbone(p, 7)
        model.eval()
        macs = _macs(model, p)
        for batch in args.batch:
            x = torch.randn(batch, 3, p["frames_kept"], p["crop"], p["crop"])
            ref, fp32_s = None, None
            for mode in modes:
                run = fx.runner(model, mode)
                t0 = time.perf_counter()
                y = run(x)
                first = time.perf_counter() - t0
                s = timeit(lambda: run(x), repeats=2 if p["crop"] > 150 else 5, warmup=0) / batch
                ref = y if ref is None else ref
                fp32_s = s if fp32_s is None else fp32_s
                cos = torch.nn.functional.cosine_similarity(y, ref, dim=1).min().item()
                rate = rates["bf16" if "bf16" in mode else "fp32"]
                floor = 2 * macs / rate
                rows.append({"config": f"{p['backbone']} {p['frames_kept']}x{p['crop']}^2", "batch": batch, "mode": mode,
                             "s_per_clip": s, "x_eager_fp32": fp32_s / s, "x_real_time": CLIP_S / s, "floor_s": floor,
                             "x_floor": s / floor, "gemm_gflops": rate / 1e9,
                             "first_call_s": first, "min_cosine": cos, **machine()})
                print(rows[-1], flush=True)
    write_table("extract", rows, keep_others_by="config")


def _macs(model, p) -> float:
    """Multiply-accumulates of one clip, counted with torch's flop counter."""
    from torch.utils.flop_counter import FlopCounterMode
    x = torch.randn(1, 3, p["frames_kept"], p["crop"], p["crop"])
    with FlopCounterMode(display=False) as fc, torch.inference_mode():
        fx.FeatureNet(model)(x)
    return fc.get_total_flops() / 2


if __name__ == "__main__":
    main()
