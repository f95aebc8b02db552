"""One runner for the stages of the ablation's sweep (sweep.py) and the study (study/run.py): each stage an MLflow child
run of the parent sweep run, timed; a stage that raises is marked FAILED (its child run too) and the caller goes on
with the others; the timings and the failed stages are collected for timings.csv, provenance and the exit code."""
from __future__ import annotations

import time


class Stages:
    """The stages of one parent run (`tracking.Sweep`); `width`: the label column of the progress lines."""

    def __init__(self, sweep, width: int = 28):
        self.sweep, self.width = sweep, width
        self.timings: list[dict] = []
        self.failed: list[str] = []

    def run(self, label: str, fn, kind: str, *, with_run_id: bool = False, columns: dict | None = None,
            hint: str = "") -> bool:
        """Run `fn` as the stage `label` (an MLflow child run of `kind`): inside the child run, or, `with_run_id`,
        called with the child's run id (a stage that logs through the client itself: a notebook, many detectors);
        `columns`: more values for its timings row; `hint`: said after a failure (where its traceback is)."""
        from . import tracking
        cid = self.sweep.child(label, kind)
        t0 = time.perf_counter()
        ok = True
        try:
            if with_run_id:
                fn(cid)
            else:
                with tracking.run(run_id=cid):
                    fn()
        except Exception as e:  # the others go on; the child run is FAILED
            ok = False
            self.failed.append(label)
            lines = str(e).strip().splitlines()
            print(f"  FAILED {label}: {type(e).__name__}: {lines[-1] if lines else ''}" + (f" {hint}" if hint else ""))
        dt = time.perf_counter() - t0
        self.sweep.end(cid, failed=not ok)
        self.timings.append({"stage": label, **(columns or {}), "status": "FINISHED" if ok else "FAILED",
                             "seconds": round(dt, 1)})
        print(f"  {'finished' if ok else 'failed':8s} {label:{self.width}s} {dt:7.1f} s", flush=True)
        return ok
