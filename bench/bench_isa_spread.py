"""How far a finished sweep's numbers move when the CPU's kernels change (the spread across machines).

Re-runs extraction and every detector of a finished `make ablation` run from its own fine-tuned checkpoint
with PyTorch, MKL and oneDNN held to plain SSE kernels (what an older or different CPU computes), in a
temporary results folder, and compares features, scores and metrics with the run's own:

    python bench/bench_isa_spread.py [--params default.yaml] [--data DIR] [--with-pixel]

Writes results/bench/isa_spread.csv. The pixel baseline is left out unless asked (under SSE kernels its 3-D
convolutions take ~10x longer); fine-tuning is not repeated (it would move the backbone as a seed does)."""
from __future__ import annotations

import argparse
import os
import shutil
import subprocess
import sys
import tempfile
from pathlib import Path

import numpy as np
import pandas as pd

from common import machine, write_table

from madri_core import modalities, params as P, paths

PLAIN = {"ATEN_CPU_CAPABILITY": "default", "MKL_ENABLE_INSTRUCTIONS": "SSE4_2", "ONEDNN_MAX_CPU_ISA": "SSE41"}


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--params", default="default.yaml")
    ap.add_argument("--data", help="dataset folder (overrides data_dir)")
    ap.add_argument("--with-pixel", action="store_true")
    args = ap.parse_args()
    p = P.load(args.params)
    name = p["name"]
    if not paths.checkpoint(name).exists() or not paths.metrics_csv(name).exists():
        sys.exit(f"{paths.run_dir(name)}: no finished sweep (run `make ablation` first)")
    models = [m for m in p["models"] if args.with_pixel or m != modalities.PIXEL]
    other = Path(tempfile.mkdtemp(prefix="madri-isa-"))
    try:
        shutil.copytree(paths.finetune_dir(name), other / name / "finetune")
        shutil.copytree(paths.cache_dir("clip_table"), other / "cache" / "clip_table")
        spec = other / f"{name}.yaml"
        spec.write_text(f"extends: {paths.params_file(args.params).resolve() if not Path(args.params).exists() else Path(args.params).resolve()}\n"
                        f"models: [{', '.join(models)}]\n")
        cmd = [sys.executable, "-m", "madri_core", "ablate", "--params", str(spec)] + (["--data", args.data] if args.data else [])
        env = {**os.environ, **PLAIN, "MADRI_RESULTS": str(other)}
        r = subprocess.run(cmd, env=env)
        if r.returncode:
            sys.exit(f"the plain-kernel sweep failed (rc {r.returncode}); its outputs: {other}")
        rows = []
        for f in sorted((other / "cache" / "features").glob("*.npz")):
            a, b = np.load(paths.cache_dir("features") / f.name), np.load(f)
            x, y = a["features"].astype(np.float64), b["features"].astype(np.float64)
            cos = (x * y).sum(1) / np.linalg.norm(x, axis=1) / np.linalg.norm(y, axis=1)
            rows.append({"what": "features", "max_abs_diff": float(np.abs(x - y).max()), "min_cosine": float(cos.min())})
        for m in models:
            mine = paths.model_dir(name, m)
            theirs = other / mine.relative_to(paths.results_dir())
            ma, mb = (pd.read_csv(d / "metrics.csv", keep_default_na=False) for d in (mine, theirs))
            ra, rb = (x[(x.kind == "all") & (x.eval_set == "full")].iloc[0] for x in (ma, mb))
            sa, sb = (pd.read_parquet(d / "scores.parquet") for d in (mine, theirs))
            rows.append({"what": m, "auroc_matched_here": float(ra.auroc_matched),
                         "auroc_matched_plain": float(rb.auroc_matched),
                         "diff": float(rb.auroc_matched) - float(ra.auroc_matched),
                         "score_max_rel_diff": float(np.abs(sa.score - sb.score).max() / np.abs(sa.score).max()),
                         "alarms_changed": int((sa.alarm != sb.alarm).sum()), "clips": len(sa)})
        write_table("isa_spread", [{**r, **machine(), "kernels": "plain SSE vs native"} for r in rows])
    finally:
        shutil.rmtree(other, ignore_errors=True)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
