"""The cost argument of the paper: the pixel autoencoder against the feature autoencoder of the same
sweep, at the paper's sizes and at the CPU default — parameters, training time per clip per epoch,
inference time per clip, peak memory above the imported libraries (one process per measurement) — and the same with the Swin3D
extraction counted into the feature path. `python bench/bench_pixel_vs_feature.py`;
writes results/bench/pixel_vs_feature.csv."""
from __future__ import annotations

import argparse
import json
import resource
import subprocess
import sys
import time

import numpy as np
import torch
from common import machine, write_table

from madri_core import params as P

FEATURE_DIM = {"base.yaml": 768 + 72 + 962, "default.yaml": 256 + 72 + 962}  # the `all` model's input


def extract_path() -> str:
    """bf16 + SDPA where bf16 runs natively (AMX, AVX512-BF16: the fastest path measured there), else OpenVINO when
    installed (fastest at the paper's size on the AVX2 machine, `bench_extract.py`), else SDPA: emulated bf16 would
    make the feature path look ~5x dearer than it is."""
    from bench_extract import bf16_emulated, gemm_rate

    from madri_core.features import openvino_available
    rates = {"bf16": gemm_rate(torch.bfloat16, n=512, repeats=2), "fp32": gemm_rate(torch.float32, n=512, repeats=2)}
    if not bf16_emulated(rates):
        return "bf16+sdpa"
    return "openvino" if openvino_available() else "sdpa"


def measure(kind: str, cfg: str, clips: int) -> dict:
    p = P.load(cfg)
    import madri_core.detectors  # noqa: F401  (everything imported: the baseline RSS below is the libraries')
    base_mb = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024
    torch.manual_seed(0)
    if kind == "pixel":
        from madri_core.models.pixel_autoencoder import PixelAutoencoder
        net = PixelAutoencoder(1, p["pixel_channels"])
        X = torch.rand(clips, 1, p["pixel_frames"], p["pixel_size"], p["pixel_size"])
        batch = p["pixel_batch_size"]
    elif kind == "feature":
        from madri_core.models.autoencoder import FeatureAutoencoder
        net = FeatureAutoencoder(FEATURE_DIM[cfg], p["ae_multi_bottleneck"], p["ae_multi_enc_layers"],
                                 p["ae_multi_dec_layers"], p["ae_dropout"])
        X = torch.randn(clips, FEATURE_DIM[cfg])
        batch = p["ae_batch_size"]
    else:  # the backbone's extraction by its fastest path on this CPU (`extract_path`), which the feature path needs first
        from madri_core.features import runner
        from madri_core.models.swin import build_backbone
        net, _ = build_backbone(p, 7)
        net.eval()
        path = extract_path()
        run = runner(net, path)
        X = torch.randn(clips, 3, p["frames_kept"], p["crop"], p["crop"])
        run(X[:1])  # warm-up
        t0 = time.perf_counter()
        for i in range(clips):
            run(X[i:i + 1])
        return {"params": sum(q.numel() for q in net.parameters()), "path": path,
                "infer_s_per_clip": (time.perf_counter() - t0) / clips,
                "train_s_per_clip_epoch": float("nan"), "peak_mb": resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024 - base_mb}
    opt = torch.optim.AdamW(net.parameters(), lr=1e-3)
    net.train()
    t0 = time.perf_counter()
    for i in range(0, clips, batch):
        xb = X[i:i + batch]
        loss = (net(xb) - xb).abs().mean()
        opt.zero_grad()
        loss.backward()
        opt.step()
    train = (time.perf_counter() - t0) / clips
    net.eval()
    t0 = time.perf_counter()
    with torch.inference_mode():
        for i in range(0, clips, batch):
            net(X[i:i + batch])
    infer = (time.perf_counter() - t0) / clips
    return {"params": sum(q.numel() for q in net.parameters()), "train_s_per_clip_epoch": train,
            "infer_s_per_clip": infer, "peak_mb": resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024 - base_mb}


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__)
    ap.add_argument("--one", nargs=3, metavar=("KIND", "CFG", "CLIPS"), help=argparse.SUPPRESS)
    args = ap.parse_args(argv)
    if args.one:
        print(json.dumps(measure(args.one[0], args.one[1], int(args.one[2]))))
        return
    rows = []
    for cfg, clips in (("base.yaml", 8), ("default.yaml", 64)):
        r = {}
        for kind in ("pixel", "feature", "extract"):
            n = 4 if kind == "extract" and cfg == "base.yaml" else clips
            if kind == "feature":
                n = 2048  # a feature row is tiny: time many for a stable figure
            out = subprocess.run([sys.executable, __file__, "--one", kind, cfg, str(n)], capture_output=True, text=True,
                                 check=True)
            r[kind] = json.loads(out.stdout.strip().splitlines()[-1])
        px, fe, ex = r["pixel"], r["feature"], r["extract"]
        for name, v in r.items():
            rows.append({"config": cfg.replace(".yaml", ""), "model": name, **{k: v[k] for k in v}})
        e2e = fe["infer_s_per_clip"] + ex["infer_s_per_clip"]
        rows.append({"config": cfg.replace(".yaml", ""), "model": "ratio pixel/feature",
                     "params": px["params"] / fe["params"],
                     "train_s_per_clip_epoch": px["train_s_per_clip_epoch"] / fe["train_s_per_clip_epoch"],
                     "infer_s_per_clip": px["infer_s_per_clip"] / fe["infer_s_per_clip"],
                     "peak_mb": px["peak_mb"] / fe["peak_mb"]})
        rows.append({"config": cfg.replace(".yaml", ""), "model": "ratio pixel/(extraction+feature)",
                     "infer_s_per_clip": px["infer_s_per_clip"] / e2e,
                     "peak_mb": px["peak_mb"] / max(fe["peak_mb"], ex["peak_mb"])})
    write_table("pixel_vs_feature", [{**r, **machine()} for r in rows])


if __name__ == "__main__":
    main()
