"""The study's run: every fold x backbone seed fine-tunes, extracts and fits every model x detector seed, each a
stage of the shared runner (`stages.Stages`, as the ablation's sweep), then the analysis; resumes."""
from __future__ import annotations

import time
from pathlib import Path

import numpy as np
import pandas as pd

from .. import modalities, params as P, paths, tracking
from ..folds import Fold
from ..stages import Stages
from .analysis import analyse, format_claims, read_claims
from .plan import (backbone_seeds, copy_shared, detector_seeds, finetune_done, fold_params, plan, run_name,
                   same_run, share_checkpoint)


def run(params_file: str, data_dir: str | None = None, progress: bool = True) -> int:
    """The whole study; resumes. Returns 1 when a stage failed (the others still ran)."""
    p = P.load(params_file)
    if data_dir:
        p = P.with_overrides(p, {"data_dir": str(Path(data_dir).resolve())})
    if p["ft_from"]:
        raise P.ParamsError(f"{params_file}: ft_from ({p['ft_from']!r}) is for a single run; the study fine-tunes "
                            "every fold on that fold's training participants (study_share reuses the single split's)")
    folds = plan(p)
    with paths.run_lock(p["name"], "study") as killed:
        if killed:
            tracking.mark_killed(f"study {p['name']}")
        return _run(p, folds, params_file, progress)


def _run(p: dict, folds: list[Fold], params_file: str, progress: bool) -> int:
    from ..pipeline import extract, finetune
    sweep = tracking.Sweep(p["name"], p, tags={"madri.params": str(params_file), "madri.kind": "study"}, kind="study")
    print(f"study {p['name']}: {len(folds)} folds; MLflow {tracking.tracking_uri()} (parent run {sweep.parent})")
    for f in folds:
        print(f"  fold {f.index}: train {', '.join(f.train)} | val {', '.join(f.val)} | test {', '.join(f.test)}")
    stages = Stages(sweep, width=34)
    failed, timings = stages.failed, stages.timings

    def stage(label: str, fn, active: bool = True):  # active False: fn(run id) logs through the client itself
        return stages.run(label, fn, label.split("/")[-1], with_run_id=not active)

    for f in folds:
        for bb in backbone_seeds(p, f.index):
            q = fold_params(p, f, bb)
            tag = f"fold{f.index}_bb{bb}"

            def do_finetune(q=q, f=f, bb=bb):
                if finetune_done(q):
                    print(f"  fine-tuning reused: {paths.finetune_dir(q['name'])}")
                    return
                if f.index == 0 and bb == p["seed"] and share_checkpoint(q, p["study_share"]):
                    print(f"  fine-tuning shared with results/{p['study_share']} (same configuration)")
                    return
                finetune.run(q, progress=progress)

            if not stage(f"{tag}/finetune", do_finetune):
                continue
            if not stage(f"{tag}/extract", lambda q=q: extract.run(q, progress=progress)):
                continue
            stage(f"{tag}/detect", lambda cid, q=q, f=f, bb=bb: _detect_all(p, q, f.index, bb, progress,
                                                                             lambda m: sweep.log_metrics(cid, m)),
                  active=False)
    t0 = time.perf_counter()
    stage("pooled", lambda: analyse(p, log=True))
    with paths.atomic_write(paths.run_dir(p["name"]) / "timings.csv") as tmp:
        pd.DataFrame(timings).to_csv(tmp, index=False)
    total = sum(t["seconds"] for t in timings)
    from .. import provenance
    provenance.write(paths.run_dir(p["name"]), f"madri study --params {p['name']}.yaml", paths.ROOT / p["data_dir"],
                     failed=failed, study_min=round(total / 60, 1))
    sweep.log_metric("study_s", total)
    sweep.end(sweep.parent, failed=bool(failed))
    claims = paths.run_dir(p["name"]) / "claims.csv"
    if claims.exists():
        print("\n" + format_claims(read_claims(claims)))
    print(f"\nstudy: {total / 60:.1f} min ({time.perf_counter() - t0:.0f} s analysis); {len(failed)} failed"
          + (f": {', '.join(failed)}" if failed else ""))
    return 1 if failed else 0


def _detect_all(p: dict, q: dict, fold: int, bb: int, progress: bool, log=None) -> None:
    """Every model x detector seed of one fold and backbone; a finished one (its metrics file) is reused.
    Each run's main metrics go to the stage's MLflow child (reused ones too, read from their files)."""
    from tqdm.auto import tqdm

    from ..pipeline import detect, extract, pixel
    runs = [(m, d) for m in p["models"] for d in detector_seeds(p, m, bb)]
    todo = [(m, d) for m, d in runs if not paths.model_metrics(run_name(p, fold, bb, d), m).exists()]
    r0 = {**q, "seed": p["seed"], "name": run_name(p, fold, bb, p["seed"])}
    if fold == 0 and bb == p["seed"] and same_run(p, q, r0):  # checked once: params and checkpoint hash
        shared = [(m, d) for m, d in todo if d == p["seed"] and copy_shared(p, r0, m)]
        if shared:
            print(f"  shared with results/{p['study_share']} (same configuration): {', '.join(m for m, _ in shared)}")
        todo = [x for x in todo if x not in shared]
    t = extract.feature_table(q) if any(m != modalities.PIXEL for m, _ in todo) else None
    for m, d in tqdm(todo, desc=f"fold {fold} backbone {bb}: detectors", disable=not progress):
        r = {**q, "seed": d, "name": run_name(p, fold, bb, d)}
        if m == modalities.PIXEL:
            pixel.run(r, progress=False)
        else:
            detect.run(r, m, progress=False, table=t)
    if log is None:
        return
    for m, d in runs:
        mm = pd.read_csv(paths.model_metrics(run_name(p, fold, bb, d), m))
        main = mm[(mm.kind == "all") & (mm.eval_set == "full")].iloc[0]
        log({f"fold{fold}/bb{bb}/seed{d}/{modalities.metric_name(m)}/{k}": float(main[k])
             for k in ("auroc_matched", "auroc_phase", "auroc", "detection_rate", "false_events_per_min")
             if np.isfinite(main[k])})
