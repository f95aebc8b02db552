"""The ablation: notebooks 01-05 through papermill over every model, one parent MLflow run with a child
run per notebook. A failing notebook marks its run FAILED, keeps the executed notebook showing the
error, and the sweep carries on; the metrics table is printed at the end."""
from __future__ import annotations

import os
import time
from contextlib import contextmanager
from pathlib import Path

import pandas as pd

from . import modalities, params, paths, provenance, tracking
from .stages import Stages
from .ingest.contract import MANIFEST
from .notebook import run_notebook


THREAD_VARS = ("OMP_NUM_THREADS", "MKL_NUM_THREADS")


@contextmanager
def kernel_threads(threads):
    """THREAD_VARS set to `threads` for the notebook kernels started inside (nothing when None), then restored."""
    saved = {k: os.environ.get(k) for k in THREAD_VARS}
    if threads:
        os.environ.update({k: str(threads) for k in THREAD_VARS})
    try:
        yield
    finally:
        for k, v in saved.items():
            if v is None:
                os.environ.pop(k, None)
            else:
                os.environ[k] = v


def thread_share(workers: int) -> str:
    """Threads for each of `workers` processes running side by side: their share of the cores."""
    return str(max(1, (os.cpu_count() or 1) // max(1, workers)))


def jobs(p: dict) -> list[tuple[str, str, dict]]:
    """(label, notebook, extra parameters) in order."""
    out = [("finetune", "01_finetune_action_recognition.ipynb", {}),
           ("extract", "02_extract_features.ipynb", {})]
    # each model by its registered notebook (the one-model notebook 03 takes the model's name), the
    # pixel baseline's notebook 04 last
    models = sorted(p["models"], key=lambda m: modalities.MODELS[m].notebook != modalities.DETECTOR_NOTEBOOK)
    out += [(m, modalities.MODELS[m].notebook, {"model": m} if modalities.MODELS[m].notebook == modalities.DETECTOR_NOTEBOOK
             else {}) for m in models]
    out.append(("compare", "05_compare_models.ipynb", {}))
    return out


def ablate(params_file: str, data_dir: str | None = None, progress: bool = True, only: list[str] | None = None,
           executor: str = "serial", threads: int | None = None) -> int:
    """The sweep of `params_file` (on `data_dir`). `only`: run just these stages (their labels: finetune, extract,
    the model names, compare) on what the others left in results/<name>/; its provenance records the update.
    `executor`: where the notebooks run (`executor.parse`; serial: here, `sweep_workers` side by side), each
    kernel with `threads` threads (default: serial, torch's own; else `executor.default_threads`)."""
    from . import executor as executors
    executors.parse(executor)
    p = params.load(params_file)
    overrides = {"data_dir": str(Path(data_dir).resolve())} if data_dir else {}
    p = params.with_overrides(p, overrides)
    root = Path(p["data_dir"]) if Path(p["data_dir"]).is_absolute() else paths.ROOT / p["data_dir"]
    if not (root / MANIFEST).exists():
        raise FileNotFoundError(f"{root}: no {MANIFEST}; generate it (`python -m madri_core simulate`) or point "
                                "data_dir at your recordings")
    params_path = str(Path(params_file).resolve() if Path(params_file).exists() else paths.params_file(params_file).resolve())
    labels = [label for label, _, _ in jobs(p)]
    unknown = sorted(set(only or ()) - set(labels))
    if unknown:
        raise ValueError(f"--only: {', '.join(unknown)} is not a stage of {p['name']} (its stages: {', '.join(labels)})")
    with paths.run_lock(p["name"], "ablate") as killed:
        if killed:  # the runs the killed sweep left RUNNING in MLflow
            n = tracking.mark_killed(f"ablation {p['name']}")
            if n:
                print(f"marked {n} MLflow run(s) of the killed sweep KILLED")
        threads = threads or executors.default_threads(executor, p)
        with executors.running(executor, p) as ex:  # Ctrl-C included: the cluster this command started stops with it
            return _ablate(p, params_path, overrides, only, ex, threads)


def notebook_task(label: str, nb: str, name: str, parameters: dict, out_name: str, threads: int | None,
                  after_failures: bool, *deps) -> dict:
    """One notebook as an executor's task (on a Dask worker its kernel starts there, with `threads` threads),
    skipped when a notebook it needs did not finish (`after_failures`: it runs once they have ended, however)."""
    from .executor import run_task

    def go():
        with kernel_threads(threads):  # the kernel inherits them
            run_notebook(nb, name, parameters, out_name=out_name)  # papermill's error names the cell
    return run_task(label, deps, go, after_failures=after_failures)


def executed_name(label: str, nb: str, extra: dict) -> str:
    """The executed copy's name of one sweep job (notebook 03 once per model)."""
    return nb if not extra else nb.replace(".ipynb", f"_{label}.ipynb")


def _on_executor(ex, stages, p: dict, params_path: str, overrides: dict, todo: list, threads) -> None:
    """The sweep's notebooks as a task graph: fine-tuning, then extraction, then every detector notebook side by
    side, then the comparison once they have all ended."""
    futures = {}

    def submit(job, deps, after_failures=False):
        label, nb, extra = job
        cid = stages.start(label, nb.split("_")[0])
        out_name = executed_name(*job)
        parameters = {"params_file": params_path, "run_id": cid, "overrides": overrides, **extra}
        fut = ex.submit(notebook_task, label, nb, p["name"], parameters, out_name, threads, after_failures, *deps)
        futures[fut] = (label, cid, out_name)
        return fut

    heads = [job for job in todo if job[0] in ("finetune", "extract")]
    tail = [job for job in todo if job[0] == "compare"]
    chain = []
    for job in heads:
        chain = [submit(job, chain)]
    models = [submit(job, chain) for job in todo if job not in heads and job not in tail]
    for job in tail:
        submit(job, chain + models, after_failures=True)
    for fut, rec in ex.as_completed(list(futures)):
        label, cid, out_name = futures[fut]
        stages.finish(label, cid, rec["status"], rec["seconds"], error=rec["error"],
                      hint=f"(see {paths.executed_notebook(p['name'], out_name)})",
                      columns={"notebook": out_name, "host": rec["host"]}, tags={"madri.host": rec["host"]})


def _serial(stages, p: dict, params_path: str, overrides: dict, todo: list, only) -> None:
    """The sweep's notebooks here, one after another (the detector notebooks `sweep_workers` at a time)."""
    def one(label: str, nb: str, extra: dict) -> None:
        out_name = executed_name(label, nb, extra)
        # papermill's execution error names the cell; the notebook keeps the traceback
        stages.run(label, lambda cid: run_notebook(nb, p["name"], {"params_file": params_path, "run_id": cid,
                                                                   "overrides": overrides, **extra}, out_name=out_name),
                   nb.split("_")[0], with_run_id=True, columns={"notebook": out_name},
                   hint=f"(see {paths.executed_notebook(p['name'], out_name)})")

    first, detectors, last = (todo[:2], todo[2:-1], todo[-1:]) if not only else ([], [], todo)
    for job in first:  # fine-tuning, then extraction: everything after needs both
        one(*job)
    if p["sweep_workers"] > 1 and len(detectors) > 1:
        # each notebook is its own kernel process writing only its own outputs: they run side by side, each
        # on its share of the cores (two kernels each spinning on every core run slower than one at a time)
        from concurrent.futures import ThreadPoolExecutor
        with kernel_threads(thread_share(p["sweep_workers"])):  # the kernels inherit them
            longest_first = sorted(detectors, key=lambda job: job[0] != modalities.PIXEL)
            with ThreadPoolExecutor(p["sweep_workers"]) as pool:
                list(pool.map(lambda job: one(*job), longest_first))
    else:
        for job in detectors:
            one(*job)
    for job in last:
        one(*job)


def _ablate(p: dict, params_path: str, overrides: dict, only: list[str] | None = None, ex=None,
            threads: int | None = None) -> int:
    from . import executor as executors
    from . import report
    ex = ex or executors.Serial()
    sweep = tracking.Sweep(p["name"], p, tags={"madri.params": params_path, "madri.executor": ex.kind})
    todo = [job for job in jobs(p) if not only or job[0] in only]
    from .pipeline.data import data_root
    hosts = executors.check(ex, str(data_root(p)), str(paths.results_dir()), tracking.tracking_uri())
    print(f"ablation {p['name']}: {len(todo)} notebooks; executor {ex.kind} on {', '.join(hosts)}; MLflow "
          f"{tracking.tracking_uri()} (parent run {sweep.parent})")
    stages = Stages(sweep, width=28, remote=ex.kind != "serial")
    timings, failed = stages.timings, stages.failed
    t_start = time.perf_counter()
    if ex.kind != "serial":
        _on_executor(ex, stages, p, params_path, overrides, todo, threads)
    else:
        with kernel_threads(threads):  # every kernel's threads (none: the kernels' own default)
            _serial(stages, p, params_path, overrides, todo, only)
    order = {label: i for i, (label, _, _) in enumerate(jobs(p))}
    if only and paths.timings_csv(p["name"]).exists():  # the stages not re-run keep their times
        kept = pd.read_csv(paths.timings_csv(p["name"])).to_dict("records")
        timings += [t for t in kept if t["stage"] not in only and t["stage"] in order]
    timings.sort(key=lambda t: order[t["stage"]])
    with paths.atomic_write(paths.timings_csv(p["name"])) as tmp:
        pd.DataFrame(timings).to_csv(tmp, index=False)
    total = time.perf_counter() - t_start  # wall time (notebooks may overlap)
    command = f"madri ablate --params {Path(params_path).name}"
    if only:
        provenance.update(paths.run_dir(p["name"]), f"{command} --only {' '.join(only)}", failed=failed)
    else:
        provenance.write(paths.run_dir(p["name"]), command, paths.ROOT / p["data_dir"], failed=failed,
                         sweep_min=round(total / 60, 1))
    sweep.log_metric("sweep_s", total)
    sweep.end(sweep.parent, failed=bool(failed))
    metrics = paths.metrics_csv(p["name"])
    if metrics.exists():
        print(f"\nmetrics ({metrics}; held-out participants {', '.join(p['test_participants'])}):")
        print(report.format_table(report.summary_table(pd.read_csv(metrics))))
    print(f"\nsweep: {total / 60:.1f} min; {len(failed)} failed" + (f": {', '.join(failed)}" if failed else ""))
    return 1 if failed else 0
