"""The study's tasks, as any executor runs them (`executor`: in this process, or on a Dask worker): a fold's
fine-tuning, its extraction, and one detector fit (a model x detector seed). Each takes plain arguments and the
records of the tasks it depends on (it is skipped when one of them failed), sets its torch threads, and returns
its record (`executor.run_task`: status, seconds, host, device, the error): the study goes on with the others
and says which failed."""
from __future__ import annotations

from .. import modalities, paths, tracking
from ..executor import run_task
from .plan import copy_shared, finetune_done, run_name, same_run, share_checkpoint

_TABLES: dict = {}  # the worker's feature table of each fold and backbone, loaded once by its first detector task


def _task(label: str, deps, threads: int | None, fn) -> dict:
    def go():
        if threads:
            import torch
            torch.set_num_threads(int(threads))
        return fn()
    return run_task(label, deps, go)


def finetune(p: dict, q: dict, fold: int, bb: int, progress: bool, threads, run_id: str, *deps) -> dict:
    """The fold's fine-tuning (reused when done; fold 0's first backbone shared with `study_share` when its
    configuration is the same), into the MLflow run `run_id`."""
    from ..pipeline import finetune as stage

    def go():
        if finetune_done(q):
            return f"fine-tuning reused: {paths.finetune_dir(q['name'])}"
        if fold == 0 and bb == p["seed"] and share_checkpoint(q, p["study_share"]):
            return f"fine-tuning shared with results/{p['study_share']} (same configuration)"
        with tracking.run(run_id=run_id):
            stage.run(q, progress=progress)
    return _task(f"fold{fold}_bb{bb}/finetune", deps, threads, go)


def extract(q: dict, fold: int, bb: int, progress: bool, threads, run_id: str, *deps) -> dict:
    """The fold's features (reused from the cache when there)."""
    from ..pipeline import extract as stage

    def go():
        with tracking.run(run_id=run_id):
            stage.run(q, progress=progress)
    return _task(f"fold{fold}_bb{bb}/extract", deps, threads, go)


def detector(p: dict, q: dict, fold: int, bb: int, model: str, seed: int, threads, *deps) -> dict:
    """One model x detector seed of a fold and backbone: reused when its metrics exist, copied from
    `study_share` when that run is this one (same parameters, same checkpoint), fitted otherwise."""
    from ..pipeline import detect, extract, pixel
    name = run_name(p, fold, bb, seed)

    def go():
        if paths.model_metrics(name, model).exists():
            return "reused"
        r0 = {**q, "seed": p["seed"], "name": run_name(p, fold, bb, p["seed"])}
        if fold == 0 and bb == p["seed"] and seed == p["seed"] and same_run(p, q, r0) and copy_shared(p, r0, model):
            return f"shared with results/{p['study_share']}"
        r = {**q, "seed": seed, "name": name}
        if model == modalities.PIXEL:
            pixel.run(r, progress=False)
            return "fitted"
        key = q["name"]
        if key not in _TABLES:
            _TABLES.clear()  # one fold's table at a time in a worker
            _TABLES[key] = extract.feature_table(q)
        detect.run(r, model, progress=False, table=_TABLES[key])
        return "fitted"
    return _task(f"fold{fold}_bb{bb}/seed{seed}/{model}", deps, threads, go)
