"""One table of every measured path's time per clip, each beside the reference path measured in the same
run: extraction per inference mode against eager fp32, with the counted floor (`bench_extract.py`); training
per memory layout against the default layout, and a fine-tuning step by every path tried against eager
channels-last, with its floor, and the training steps by how they use the two cores, as throughput against
one process on both (`bench_train.py`); ingestion before / after and extraction end to end with
decoding ahead (`bench_ingest.py`). Reads results/bench/extract.csv, train.csv, train_step.csv, threads.csv and ingest.csv
(whichever exist: a missing one is named) and prints; `make bench` runs it last.
`python bench/summary.py`; writes results/bench/summary.csv."""
from __future__ import annotations

import csv
import sys

from common import write_table

from madri_core import paths


def _read(name: str) -> list[dict] | None:
    f = paths.bench_table(name)
    if not f.exists():
        print(f"{f}: not measured yet (python bench/bench_{name}.py)", file=sys.stderr)
        return None
    with open(f, newline="") as fh:
        return list(csv.DictReader(fh))


def rows() -> list[dict]:
    out = []
    for r in _read("extract") or []:
        out.append({"stage": "extraction", "config": r["config"], "path": r["mode"], "batch": r["batch"],
                    "s_per_clip": float(r["s_per_clip"]), "s_per_epoch": "", "reference": "eager fp32",
                    "x_reference": float(r["x_eager_fp32"]), "floor_s": float(r["floor_s"]),
                    "x_floor": float(r["x_floor"]), "cpu": r["cpu"], "isa": r["isa"]})
    train = _read("train") or []
    for r in train:
        out.append({"stage": r["training"], "config": r["config"], "path": r["layout"], "batch": "",
                    "s_per_clip": float(r["s_per_clip"]), "s_per_epoch": float(r["s_per_epoch"]),
                    "reference": "before (contiguous)",
                    "x_reference": float(r["speedup"]), "floor_s": "", "x_floor": "", "cpu": r["cpu"],
                    "isa": r["isa"]})
    steps = _read("train_step") or []
    ref = next((r for r in steps if "the suite's" in r["path"]), None)
    for r in steps:
        out.append({"stage": r["training"], "config": r["config"], "path": r["path"], "batch": 8,
                    "s_per_clip": float(r["s_per_clip"]), "s_per_epoch": "", "reference": ref["path"] if ref else "",
                    "x_reference": float(r["x_reference"]), "floor_s": float(r["floor_s"]) / 8,
                    "x_floor": float(r["x_floor"]), "cpu": r["cpu"], "isa": r["isa"]})
    for r in _read("threads") or []:  # throughput: clips per second of all processes together, as a ratio
        out.append({"stage": r["training"], "config": r["config"], "path": r["case"], "batch": 8,
                    "s_per_clip": float(r["s_per_step_each"]) / 8 / int(r["processes"]), "s_per_epoch": "",
                    "reference": "one process, 2 threads", "x_reference": float(r["throughput_x"]), "floor_s": "",
                    "x_floor": "", "cpu": r["cpu"], "isa": r["isa"]})
    for r in _read("ingest") or []:
        if not r.get("path"):
            continue  # the sensor and scene-graph block rates: no before / after
        end = r["config"].startswith("extraction end to end")
        out.append({"stage": "extraction end to end" if end else "ingestion (decode + preprocess)",
                    "config": r["config"], "path": r["path"], "batch": "", "s_per_clip": float(r["decode_preprocess_s_per_clip"]),
                    "s_per_epoch": "", "reference": "decoded in line" if end else "before (channels-last resize)",
                    "x_reference": float(r["x_before"]), "floor_s": "", "x_floor": "", "cpu": r["cpu"], "isa": r["isa"]})
    return out


def main(argv=None):
    got = rows()
    if not got:
        print("nothing measured yet: run make bench", file=sys.stderr)
        return 1
    write_table("summary", got)
    return 0


if __name__ == "__main__":
    sys.exit(main())
