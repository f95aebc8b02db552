"""The run identities of every parameter set, to check that a change to the parameters' code moved none of them:
fine-tuning's resume identity (`finetune.config_id`) and a detector run's (`study.detector_identity`, hashed) of each
params file and, for the study's sets, of each fold x backbone seed. Run it before and after, and diff.

    python tools/identities.py --data data/sim_default_seed0 > before.txt   # (a study set needs a dataset for its folds)
"""
from __future__ import annotations

import argparse
import hashlib
import json

from madri_core import finetune as ft, params as P, paths, study


def digest(q: dict) -> str:
    return hashlib.sha256(json.dumps(study.detector_identity(q), sort_keys=True, default=str).encode()).hexdigest()[:12]


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--data", help="the dataset the study sets' folds are drawn from (default: each set's data_dir)")
    a = ap.parse_args()
    for f in sorted(paths.PARAMS.glob("*.yaml")):
        p = P.load(f)
        if a.data:
            p = P.with_overrides(p, {"data_dir": a.data})
        print(f"{f.name}: finetune {ft.config_id(p)} detect {digest(p)}")
        if p["study_folds"] and f.stem.endswith("study"):
            try:
                folds = study.plan(p)
            except (ValueError, FileNotFoundError) as e:
                print(f"  its folds: not drawn from {p['data_dir']} ({e})")
                continue
            for fold in folds:
                for bb in study.backbone_seeds(p, fold.index):
                    q = study.fold_params(p, fold, bb)
                    print(f"  {q['name']}: finetune {ft.config_id(q)} detect {digest(q)}")


if __name__ == "__main__":
    main()
