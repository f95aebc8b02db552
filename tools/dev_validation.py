"""Development scores, never on the test participants nor the confirmation set: each model fitted as the
pipeline fits it (`pipeline.detect.make_detector` / `design`: normal training clips, the validation split's
early-stopping and calibration parts), then scored on a development set, with the time-matched AUROC per failure
kind, the share of normal clips over the calibrated threshold, and the fit time.

The development set is either the validation participants' videos (whose normal clips also serve early stopping
and calibration: biased in the autoencoders' favour, and the default's validation participant has 2 failure
kinds), or, with --eval-data, every recording of a dataset of its own (e.g. `simulate --profile default --seed 7
--out data/sim_dev_seed7`), scored by the detectors fitted on the run's training participants.

    python tools/dev_validation.py --params default.yaml --eval-data data/sim_dev_seed7 --models all fused phase_knn
"""
from __future__ import annotations

import argparse
import time
from pathlib import Path

import numpy as np
import pandas as pd

from madri_core import params as P, report
from madri_core.pipeline import extract
from madri_core.pipeline.data import validation_parts
from madri_core.pipeline.detect import design, make_detector, model_blocks


def eval_table(p: dict, data: str | None):
    if not data:
        return None
    q = P.with_overrides(p, {"data_dir": str(Path(data).resolve())}, "--eval-data")
    try:
        return extract.feature_table(q)
    except FileNotFoundError:
        extract.run(q)  # the run's backbone on the development recordings (into the feature cache)
        return extract.feature_table(q)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--params", default="default.yaml")
    ap.add_argument("--models", nargs="+", default=["all", "fused", "phase_knn", "phase_gauss"])
    ap.add_argument("--eval-data", help="a development dataset: score every recording of it")
    ap.add_argument("--blocks", action="store_true", help="fused models: also each block's evidence on its own")
    ap.add_argument("--set", nargs="*", default=[], metavar="KEY=YAML", help="parameter overrides")
    a = ap.parse_args()
    p = P.load(a.params)
    if a.set:
        import yaml
        p = P.with_overrides(p, {k: yaml.safe_load(v) for k, v in (s.split("=", 1) for s in a.set)}, "--set")
    t = extract.feature_table(p)
    dev = eval_table(p, a.eval_data)
    rows = []
    for model in a.models:
        X, ok, split, normal_video = design(p, model, t)
        tr = ok & (split == "train") & normal_video
        stop, cal = validation_parts(t.clips, p)
        det = make_detector(p, model, {b: v.shape[1] for b, v in model_blocks(p, model, t).items()}, progress=False)
        t0 = time.perf_counter()
        det.fit(X[tr], X_val=X[ok & stop], X_cal=X[ok & cal], groups=t.clips.episode.to_numpy()[tr])
        fit_s = time.perf_counter() - t0
        if dev is None:
            keep, clips, Xs = ok & (split == "val"), t.clips, X
        else:
            Xs, okd, _, _ = design(p, model, dev)
            keep, clips = okd & dev.clips.labelled.to_numpy(bool), dev.clips
        df = clips[keep].copy()
        t1 = time.perf_counter()
        df["split"], df["score"] = "test", det.decision_function(Xs[keep])
        score_ms = 1000 * (time.perf_counter() - t1) / max(int(keep.sum()), 1)
        m = report.model_metrics({**p, "bootstrap": 50}, model, df, det.threshold_, det.threshold_)
        full = m[m.eval_set == "full"].set_index("kind")
        normal_rows = df[df.anomaly_type == ""]
        row = {"model": model, "fit_s": round(fit_s, 1), "ms/clip": round(score_ms, 2),
               "left_out": int((~keep).sum()), **full.auroc_matched.round(2).to_dict(),
               "fa_share": round(float((normal_rows.score > det.threshold_).mean()), 3)}
        rows.append(row)
        print(pd.DataFrame([row]).to_string(index=False), flush=True)
        if a.blocks and hasattr(det, "block_pvalues"):  # each block's evidence as a scorer of its own
            for b, ev in det.block_errors(Xs[keep]).items():
                dfb = df.assign(score=np.nan_to_num(ev, nan=0.0))
                mb = report.model_metrics({**p, "bootstrap": 50}, f"{model}:{b}", dfb, 1.0, 1.0)
                fb = mb[mb.eval_set == "full"].set_index("kind")
                rows.append({"model": f"  {model}:{b}", **fb.auroc_matched.round(2).to_dict()})
    print(pd.DataFrame(rows).to_string(index=False))


if __name__ == "__main__":
    main()
