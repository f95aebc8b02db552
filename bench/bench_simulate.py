"""Generation time per episode and in total, for each profile (smoke, default, study): `make bench` (or python bench/bench_simulate.py).
Prints a table and writes results/bench/simulate.csv."""
from __future__ import annotations

import argparse
import statistics
import tempfile
from pathlib import Path

from common import machine, write_table

from madri_core.sim.dataset import Options, generate_dataset


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__)
    ap.add_argument("--profiles", nargs="+", default=["smoke", "default", "study"])
    args = ap.parse_args(argv)
    rows = []
    for profile in args.profiles:
        with tempfile.TemporaryDirectory() as tmp:
            stats = generate_dataset(Path(tmp) / profile, Options(profile=profile), progress=True)
        per = list(stats["episode_s"].values())
        rows.append({"profile": profile, "episodes": stats["episodes"], "workers": stats["workers"],
                     "total_s": round(stats["total_s"], 1), "episode_mean_s": round(statistics.mean(per), 2),
                     "episode_max_s": round(max(per), 2), **machine()})
    write_table("simulate", rows)


if __name__ == "__main__":
    main()
