"""The smoke study through each executor: wall time of `--executor serial` against `--executor local:2`, both with
`--threads 1`, every task run (fine-tunings included), and whether their claims, pooled and per-kind tables are
the same bytes. Everything in a results folder of its own (results/bench/study_executors_work, kept: a rerun
regenerates only what is missing of the dataset and the smoke sweep). Prints a table and writes
results/bench/study_executors.csv. `python bench/bench_study_executors.py` (~15 min on 2 cores)."""
from __future__ import annotations

import argparse
import os
import shutil
import subprocess
import sys
import time
from pathlib import Path

from common import machine, write_table

from madri_core import paths

OUTPUTS = ("claims.csv", "pooled.csv", "by_kind.csv")


def _run(argv, env) -> float:
    t0 = time.perf_counter()
    r = subprocess.run([sys.executable, "-m", "madri_core", *argv], env=env, cwd=paths.ROOT, capture_output=True,
                       text=True)
    if r.returncode != 0:
        sys.exit(f"{' '.join(argv[:3])} failed:\n{r.stdout[-3000:]}\n{r.stderr[-3000:]}")
    return time.perf_counter() - t0


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__)
    ap.add_argument("--workers", type=int, default=2, help="the local cluster's worker processes")
    args = ap.parse_args(argv)
    work = paths.bench_table("study_executors").parent / "study_executors_work"
    env = {k: v for k, v in os.environ.items() if k != "MLFLOW_TRACKING_URI"}
    env["MADRI_RESULTS"] = str(work / "results")
    data = work / "data"
    if not (data / "manifest.csv").exists():
        _run(["simulate", "--profile", "smoke", "--out", str(data), "--force"], env)
    if not (work / "results" / "smoke" / "metrics.csv").exists():  # the smoke sweep: fold 0 shares its run
        _run(["ablate", "--params", "smoke.yaml", "--data", str(data)], env)
    rows, outputs = [], {}
    for executor in ("serial", f"local:{args.workers}"):
        name = "smoke_study_serial" if executor == "serial" else "smoke_study_local"
        shutil.rmtree(work / "results" / name, ignore_errors=True)  # every task runs again
        pfile = work / f"{name}.yaml"
        pfile.write_text("extends: smoke_study.yaml\n")
        wall = _run(["study", "--params", str(pfile), "--data", str(data), "--quiet", "--threads", "1",
                     "--executor", executor], env)
        outputs[executor] = {f: (work / "results" / name / f).read_bytes() for f in OUTPUTS}
        rows.append({"executor": executor, "threads_per_task": 1, "wall_s": round(wall, 1)})
    same = outputs["serial"] == outputs[f"local:{args.workers}"]
    for r in rows:
        r["ratio_to_serial"] = round(r["wall_s"] / rows[0]["wall_s"], 3)
        r["outputs_identical"] = same
        r.update(machine())
    write_table("study_executors", rows)
    if not same:
        sys.exit("the executors' outputs differ")


if __name__ == "__main__":
    main()
