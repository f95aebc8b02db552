"""One runner for the stages of the ablation's sweep (sweep.py) and the study (study/run.py): each stage an MLflow child
run of the parent sweep run, timed; a stage that raises is marked FAILED (its child run too) and the caller goes on
with the others; the timings and the failed stages are collected for timings.csv, provenance and the exit code. A
stage run by an executor's task elsewhere is `start`ed here and `finish`ed with the task's record."""
from __future__ import annotations

import time


def error_line(e: Exception) -> str:
    """An exception as one line: its type and the last line of its message (papermill's names the cell)."""
    lines = str(e).strip().splitlines()
    return f"{type(e).__name__}: {lines[-1] if lines else ''}"


class Stages:
    """The stages of one parent run (`tracking.Sweep`); `width`: the label column of the progress lines."""

    def __init__(self, sweep, width: int = 28, remote: bool = False):
        self.sweep, self.width, self.remote = sweep, width, remote  # remote: say each stage's host
        self.timings: list[dict] = []
        self.failed: list[str] = []

    def start(self, label: str, kind: str) -> str:
        """The stage's MLflow child run (RUNNING), for a stage run elsewhere (an executor's task); `finish` ends it."""
        return self.sweep.child(label, kind)

    def finish(self, label: str, run_id: str, status: str, seconds: float, *, error: str = "", hint: str = "",
               columns: dict | None = None, tags: dict | None = None) -> bool:
        """Record a stage's outcome (status FINISHED, FAILED or SKIPPED: a stage it needed did not finish): its
        child run ended (FAILED unless it finished), tagged, timed; a failure said with its error."""
        ok = status == "FINISHED"
        if status == "FAILED":
            self.failed.append(label)
            print(f"  FAILED {label}: {error}" + (f" {hint}" if hint else ""))
        for k, v in (tags or {}).items():
            self.sweep.client.set_tag(run_id, k, v)
        self.sweep.end(run_id, failed=not ok)
        self.timings.append({"stage": label, **(columns or {}), "status": status, "seconds": round(seconds, 1)})
        print(f"  {status.lower():8s} {label:{self.width}s} {seconds:7.1f} s"
              + (f"  ({columns['host']})" if columns and columns.get("host") and self.remote else ""), flush=True)
        return ok

    def run(self, label: str, fn, kind: str, *, with_run_id: bool = False, columns: dict | None = None,
            hint: str = "") -> bool:
        """Run `fn` as the stage `label` (an MLflow child run of `kind`): inside the child run, or, `with_run_id`,
        called with the child's run id (a stage that logs through the client itself: a notebook, many detectors);
        `columns`: more values for its timings row; `hint`: said after a failure (where its traceback is)."""
        from . import tracking
        cid = self.start(label, kind)
        t0 = time.perf_counter()
        error = ""
        try:
            if with_run_id:
                fn(cid)
            else:
                with tracking.run(run_id=cid):
                    fn()
        except Exception as e:  # the others go on; the child run is FAILED
            error = error_line(e)
        return self.finish(label, cid, "FAILED" if error else "FINISHED", time.perf_counter() - t0, error=error,
                           hint=hint, columns=columns)
