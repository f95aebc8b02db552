"""Generation time per episode and in total, for both profiles: `make bench` (or python bench/bench_simulate.py).
Prints a table and writes results/bench/simulate.csv."""
from __future__ import annotations

import argparse
import csv
import os
import platform
import statistics
import tempfile
from pathlib import Path

from madri_core import paths
from madri_core.sim.dataset import Options, generate_dataset


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__)
    ap.add_argument("--profiles", nargs="+", default=["smoke", "default"])
    args = ap.parse_args(argv)
    rows = []
    for profile in args.profiles:
        with tempfile.TemporaryDirectory() as tmp:
            stats = generate_dataset(Path(tmp) / profile, Options(profile=profile), progress=True)
        per = list(stats["episode_s"].values())
        rows.append({"profile": profile, "episodes": stats["episodes"], "workers": stats["workers"],
                     "total_s": round(stats["total_s"], 1), "episode_mean_s": round(statistics.mean(per), 2),
                     "episode_max_s": round(max(per), 2),
                     "cpu": platform.processor() or platform.machine(), "cores": os.cpu_count()})
    out = paths.bench_dir() / "simulate.csv"
    out.parent.mkdir(parents=True, exist_ok=True)
    with open(out, "w", newline="") as f:
        w = csv.DictWriter(f, fieldnames=list(rows[0]))
        w.writeheader()
        w.writerows(rows)
    print(f"\n{'profile':<9}{'episodes':>9}{'workers':>8}{'total s':>9}{'s/episode':>10}{'max s':>7}")
    for r in rows:
        print(f"{r['profile']:<9}{r['episodes']:>9}{r['workers']:>8}{r['total_s']:>9}{r['episode_mean_s']:>10}"
              f"{r['episode_max_s']:>7}")
    print(f"written: {out}")


if __name__ == "__main__":
    main()
