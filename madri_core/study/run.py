"""The study's run: every fold x backbone seed fine-tunes, extracts and fits every model x detector seed, then the
analysis; resumes. Each is a task (`study.tasks`) of an executor (`executor`: one after another here, or a task
graph on Dask workers), each stage an MLflow child of the study's run (`stages.Stages`, as the ablation's sweep)."""
from __future__ import annotations

import time
from pathlib import Path

import numpy as np
import pandas as pd
from tqdm.auto import tqdm

from .. import modalities, params, paths, tracking
from ..folds import Fold
from ..stages import Stages
from . import tasks
from .analysis import analyse, detector_runs, format_claims, read_claims
from .plan import backbone_seeds, detector_seeds, fold_params, plan, run_name


def run(params_file: str, data_dir: str | None = None, progress: bool = True, executor: str = "serial",
        threads: int | None = None) -> int:
    """The whole study; resumes. Returns 1 when a stage failed (the others still ran). `executor`: where its
    tasks run (`executor.parse`: serial, local:N, tcp://HOST:PORT, slurm); `threads`: each task's torch threads
    (default: `executor.default_threads`). The outputs do not depend on the executor at equal `threads`."""
    from .. import executor as executors
    p = params.load(params_file)
    if data_dir:
        p = params.with_overrides(p, {"data_dir": str(Path(data_dir).resolve())})
    if p["ft_from"]:
        raise params.ParamsError(f"{params_file}: ft_from ({p['ft_from']!r}) is for a single run; the study fine-tunes "
                            "every fold on that fold's training participants (study_share reuses the single split's)")
    executors.parse(executor)
    if threads is not None and threads < 1:
        raise executors.ExecutorError(f"--threads must be >= 1, got {threads}")
    folds = plan(p)
    threads = threads or executors.default_threads(executor, p)
    with paths.run_lock(p["name"], "study") as killed:
        if killed:
            tracking.mark_killed(f"study {p['name']}")
        with executors.running(executor, p) as ex:  # Ctrl-C included: the cluster this command started stops with it
            return _run(p, folds, params_file, progress, ex, threads)


def tasks_of(p: dict) -> pd.DataFrame:
    """The study's tasks, one row each: fold, backbone seed, kind (finetune, extract, or the model a detector task
    fits) and detector seed."""
    rows = [{"fold": f.index, "bb": bb, "kind": k, "seed": None} for f in plan(p) for bb in backbone_seeds(p, f.index)
            for k in ("finetune", "extract")]
    rows += [{"fold": f, "bb": bb, "kind": m, "seed": d} for f, bb, m, d in detector_runs(p)]
    return pd.DataFrame(rows)


def sizing(p: dict, costs_from: str = "") -> pd.DataFrame:
    """Tasks per kind, and with `costs_from` (a finished run's name) the seconds that kind took in its
    timings.csv and the serial seconds all of them add up to."""
    out = tasks_of(p).groupby("kind", sort=False).size().rename("tasks").to_frame()
    if costs_from:
        f = paths.run_dir(costs_from) / "timings.csv"
        if not f.exists():
            raise FileNotFoundError(f"{f}: no timings of a finished run {costs_from!r} to size the study with")
        t = pd.read_csv(f).drop_duplicates("stage", keep="last").set_index("stage").seconds
        out["seconds_each"] = [float(t.get(k, np.nan)) for k in out.index]
        out["seconds_total"] = out.tasks * out.seconds_each
    return out


def _run(p: dict, folds: list[Fold], params_file: str, progress: bool, ex, threads: int | None) -> int:
    from .. import executor as executors
    from ..pipeline.data import data_root
    sweep = tracking.Sweep(p["name"], p, tags={"madri.params": str(params_file), "madri.kind": "study",
                                              "madri.executor": ex.kind}, kind="study")
    hosts = executors.check(ex, str(data_root(p)), str(paths.results_dir()), tracking.tracking_uri())
    print(f"study {p['name']}: {len(folds)} folds; executor {ex.kind} on {', '.join(hosts)}, "
          f"{threads or 'default'} thread(s) a task; MLflow {tracking.tracking_uri()} (parent run {sweep.parent})")
    for f in folds:
        print(f"  fold {f.index}: train {', '.join(f.train)} | val {', '.join(f.val)} | test {', '.join(f.test)}")
    graph = _Graph(p, ex, sweep, threads, progress)
    for f in folds:
        for bb in backbone_seeds(p, f.index):
            graph.fold(f, bb)
    graph.collect()
    return _wrap_up(p, graph.stages, sweep)


class _Graph:
    """The study's tasks on an executor: each fold x backbone's fine-tuning, extraction and detector fits, each
    stage an MLflow child run finished with its tasks' records (serial: as each task ends; else as they come)."""

    def __init__(self, p: dict, ex, sweep, threads, progress: bool):
        self.p, self.ex, self.sweep, self.threads, self.progress = p, ex, sweep, threads, progress
        self.serial = ex.kind == "serial"
        self.stages = Stages(sweep, width=34, remote=not self.serial)
        self.task_progress = progress and self.serial  # a worker's progress bars would interleave with the others'
        self.detect_stages = []  # (label, run id, fold, bb, its (model, seed) runs, their futures, when submitted)
        self.futures = {}  # future -> (label, run id) of a stage task, None for a detector task

    def submit(self, fn, *args, stage=None):
        fut = self.ex.submit(fn, *args)
        self.futures[fut] = stage
        if self.serial and stage is not None:  # it has run: say so now, as it happened
            self.finish(fut.result(), *stage)
        return fut

    def fold(self, f: Fold, bb: int) -> None:
        p, threads, tag = self.p, self.threads, f"fold{f.index}_bb{bb}"
        q = fold_params(p, f, bb)
        cid = self.stages.start(f"{tag}/finetune", "finetune")
        ft = self.submit(tasks.finetune, p, q, f.index, bb, self.task_progress, threads, cid,
                         stage=(f"{tag}/finetune", cid))
        cid = self.stages.start(f"{tag}/extract", "extract")
        ext = self.submit(tasks.extract, q, f.index, bb, self.task_progress, threads, cid, ft,
                          stage=(f"{tag}/extract", cid))
        cid = self.stages.start(f"{tag}/detect", "detect")
        runs = [(m, d) for m in p["models"] for d in detector_seeds(p, m, bb)]
        t0 = time.perf_counter()
        shown = tqdm(runs, desc=f"fold {f.index} backbone {bb}: detectors", disable=not self.task_progress)
        dets = [self.submit(tasks.detector, p, q, f.index, bb, m, d, threads, ext) for m, d in shown]
        self.detect_stages.append((f"{tag}/detect", cid, f.index, bb, runs, dets, t0))
        if self.serial:
            self.finish_detect(*self.detect_stages[-1])

    def collect(self) -> None:
        """Every task's outcome as it ends (an executor's graph), then each detect stage's."""
        if self.serial:
            return
        bar = tqdm(total=len(self.futures), desc="study tasks", disable=not self.progress)
        for fut, rec in self.ex.as_completed(list(self.futures)):
            bar.update()
            if self.futures[fut] is not None:
                self.finish(rec, *self.futures[fut])
            elif rec["status"] == "FAILED":
                print(f"  FAILED {rec['label']}: {rec['error']}")
        bar.close()
        for entry in self.detect_stages:
            self.finish_detect(*entry)

    def finish(self, rec: dict, label: str, cid: str) -> None:
        if rec.get("note"):
            print(f"  {rec['note']}")
        self.stages.finish(label, cid, rec["status"], rec["seconds"], error=rec["error"],
                           columns={"host": rec["host"], "device": rec["device"]},
                           tags={"madri.host": rec["host"], "madri.device": rec["device"]})

    def finish_detect(self, label, cid, fold, bb, runs, dets, t0) -> None:
        recs = [d.result() for d in dets]
        bad = [r for r in recs if r["status"] != "FINISHED"]
        for (m, d), r in zip(runs, recs):  # each detector task a run of its own under the stage's, where it ran
            metrics = _main_metrics(self.p, fold, bb, m, d) if r["status"] == "FINISHED" else {}
            self.sweep.task(cid, r["label"], {"madri.host": r["host"], "madri.device": r["device"], "madri.model": m,
                                              "madri.seed": str(d), "madri.outcome": r.get("note") or r["status"]},
                            metrics, failed=r["status"] != "FINISHED")
            if not bad:  # and the stage's, as one table of the fold's runs
                self.sweep.log_metrics(cid, {f"fold{fold}/bb{bb}/seed{d}/{modalities.metric_name(m)}/{k}": v
                                             for k, v in metrics.items()})
        status = "FINISHED" if not bad else ("FAILED" if any(r["status"] == "FAILED" for r in bad) else "SKIPPED")
        host = ",".join(sorted({r["host"] for r in recs}))
        done = pd.Series([r.get("note", "") or r["status"].lower() for r in recs]).value_counts()
        print(f"  {label}: " + ", ".join(f"{n} {what}" for what, n in done.items()))
        seconds = (time.perf_counter() - t0) if self.serial else sum(r["seconds"] for r in recs)
        self.stages.finish(label, cid, status, seconds, error="; ".join(f"{r['label']}: {r['error']}" for r in bad[:3]),
                           columns={"host": host, "device": ",".join(sorted({r["device"] for r in recs} - {""}))},
                           tags={"madri.host": host})


def _wrap_up(p: dict, stages: Stages, sweep) -> int:
    """The pooled analysis, timings.csv, provenance, the parent run's end and the claims table; the exit code."""
    from .. import provenance
    failed, timings = stages.failed, stages.timings
    t0 = time.perf_counter()
    stages.run("pooled", lambda: analyse(p, log=True), "pooled")
    with paths.atomic_write(paths.run_dir(p["name"]) / "timings.csv") as tmp:
        pd.DataFrame(timings).to_csv(tmp, index=False)
    total = sum(t["seconds"] for t in timings)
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


def _main_metrics(p: dict, fold: int, bb: int, model: str, seed: int) -> dict:
    """A finished detector run's main metrics (every test video, all kinds), read from its metrics file."""
    mm = pd.read_csv(paths.model_metrics(run_name(p, fold, bb, seed), model))
    main = mm[(mm.kind == "all") & (mm.eval_set == "full")].iloc[0]
    return {k: float(main[k]) for k in ("auroc_matched", "auroc_phase", "auroc", "detection_rate", "false_events_per_min")
            if np.isfinite(main[k])}
