"""Every model's metrics of a run recomputed from its stored clip scores and detector (as `pipeline.detect` computes
them), into one CSV: run it on two commits and compare the files byte for byte, to show that a change of the
scoring or events code leaves `metrics.csv` as it was.

    python tools/recompute_metrics.py --params default.yaml --out /tmp/metrics_after.csv
"""
from __future__ import annotations

import argparse

import pandas as pd

from madri_core import params as P, paths, report
from madri_core.detectors import Detector
from madri_core.scoring import fit_threshold


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--params", default="default.yaml")
    ap.add_argument("--out", required=True)
    a = ap.parse_args()
    p = P.load(a.params)
    rows = []
    for model in p["models"]:
        scores, det_file = paths.scores_file(p["name"], model), paths.detector_file(p["name"], model)
        if not scores.exists() or not (det_file / "detector.json").exists():
            print(f"{model}: no stored scores or detector, left out")
            continue
        det = Detector.load(det_file)  # our own run's file
        thr_k = fit_threshold(det.val_scores_, "mean_std", k=p["threshold_k"])
        rows.append(report.model_metrics(p, model, pd.read_parquet(scores), det.threshold_, thr_k))
    pd.concat(rows, ignore_index=True).to_csv(a.out, index=False)
    print(f"{len(rows)} models -> {a.out}")


if __name__ == "__main__":
    main()
