"""The participant-cross-validated study (`make study`, params/study.yaml): every fold fine-tunes its own
backbone, extracts, and fits every model with several detector seeds; the pooled analysis ranks anomalous
clips only against normal-video clips of the same fold at the same clip index (or task phase), compares
models with a paired bootstrap over videos and writes the claims table.

    results/<name>/fold{f}_bb{b}/            one fold x backbone seed: finetune/ (checkpoint, grammar)
    results/<name>/fold{f}_bb{b}/seed{d}/    one detector seed: models/<model>/{scores.parquet,metrics.csv}
    results/<name>/scores.parquet            every run's test and validation clip scores, long format
    results/<name>/metrics.csv               per fold x backbone x seed x model (evaluate's columns)
    results/<name>/pooled.csv                per model, pooled over folds (and seeds): matched AUROC [CI], ...
    results/<name>/by_kind.csv               per model x failure kind, pooled
    results/<name>/claims.csv                claim | paper | ours, difference [95 % CI] | verdict (all kinds,
                                             then per kind)
    results/<name>/curve.csv                 false alarms / detection / delay as the threshold moves

A finished stage is reused: fine-tuning by its checkpoint and grammar (fold 0, backbone seed 0 takes the
single-split run's when it has the same configuration), extraction by the feature cache, a detector by
its metrics file. Pixel baseline and the rule scorers do not depend on the backbone: they run with
backbone seed 0 only; the rules are deterministic, so they run with detector seed 0 only.
"""
from __future__ import annotations

from .analysis import (BEST_PAIR, BEST_RULE, CLAIMS, KEEP, PAIRS, analyse, by_kind, claims, collect, common_clips,
                       curve, detector_runs, format_claims, pooled, read_claims, resolve_claims)
from .plan import (backbone_seeds, detector_identity, detector_seeds, fold_params, participants_of, plan, run_name,
                   same_run, share_checkpoint, share_detector)
from .run import run, sizing, tasks_of

__all__ = ["BEST_PAIR", "BEST_RULE", "CLAIMS", "KEEP", "PAIRS", "analyse", "backbone_seeds", "by_kind", "claims",
           "collect", "common_clips", "curve", "detector_identity", "detector_runs", "detector_seeds", "fold_params",
           "format_claims", "participants_of", "plan", "pooled", "read_claims", "resolve_claims", "run", "run_name",
           "same_run", "share_checkpoint", "share_detector", "sizing", "tasks_of"]
