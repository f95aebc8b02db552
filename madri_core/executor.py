"""Where the study's tasks run (`study --executor`).

- `serial` (the default, and the reference): one task after another in this process.
- `local:N`: a Dask `LocalCluster` of N worker processes on this machine, one task at a time each.
- `tcp://HOST:PORT`: the workers of a running Dask scheduler (`dask scheduler`, `dask worker ...`).
- `slurm`: a `dask_jobqueue.SLURMCluster`, one Slurm job per worker, sized by the parameters' `cluster_*` keys.

A task is a plain function of picklable arguments (`study.tasks`): it names its inputs (the run folders and
caches the stages write atomically, under locks) and returns a small record (status, seconds, host, device).
A task whose worker dies is run again on another worker (Dask's rescheduling); it writes the same files. Every
worker must see the repository's results/ and the dataset on a shared filesystem, and, across hosts, one
MLflow tracking server: `check` refuses clearly otherwise. Worker processes of a `local:N` cluster die with
the command that started them (`lifetime.die_with_parent`)."""
from __future__ import annotations

import logging
import os
import sys
from contextlib import contextmanager


class ExecutorError(ValueError):
    """An executor that cannot run the study as asked (its spec, its workers' view of the data)."""


def parse(spec: str) -> tuple[str, str]:
    """('serial' | 'local' | 'tcp' | 'slurm', its argument) of an --executor value."""
    spec = (spec or "serial").strip()
    if spec in ("serial", "slurm"):
        return spec, ""
    if spec.startswith("local:"):
        n = spec.split(":", 1)[1]
        if not n.isdigit() or int(n) < 1:
            raise ExecutorError(f"--executor {spec}: local:N needs a number of workers N >= 1")
        return "local", n
    if spec.startswith("tcp://"):
        return "tcp", spec
    raise ExecutorError(f"--executor {spec!r}: expected serial, local:N, tcp://HOST:PORT or slurm")


def default_threads(spec: str, p: dict) -> int | None:
    """Each task's torch threads when --threads is not given: serial, torch's own default (None); local:N, this
    machine's cores shared by the N workers; slurm, a job's cores; a running scheduler, what its workers have."""
    kind, arg = parse(spec)
    if kind == "local":
        return max(1, (os.cpu_count() or 1) // int(arg))
    if kind == "slurm":
        return int(p["cluster_cores"])
    return None


class Done:
    """A serial task's result, shaped like a future."""

    def __init__(self, value):
        self.value = value

    def result(self):
        return self.value


class Serial:
    """Each task runs when it is submitted, in this process."""

    kind = "serial"

    def submit(self, fn, *args):
        return Done(fn(*(a.value if isinstance(a, Done) else a for a in args)))  # as Dask hands a task its inputs

    def as_completed(self, futures):
        for f in futures:
            yield f, f.result()

    def close(self):
        pass


def _die_with_parent_plugin():
    """A Dask worker plugin: the worker process is killed when the process that started it dies (a LocalCluster's
    nannies live in the command's own process)."""
    from distributed import WorkerPlugin

    class DieWithParent(WorkerPlugin):
        name = "madri-die-with-parent"

        def setup(self, worker):
            from .lifetime import die_with_parent
            die_with_parent(os.getppid())

    return DieWithParent()


class Dask:
    """A Dask client on a LocalCluster, a running scheduler, or a SLURMCluster."""

    def __init__(self, spec: str, p: dict):
        from distributed import Client
        self.kind, arg = parse(spec)
        self.cluster = None
        if self.kind == "local":
            from distributed import LocalCluster
            self.cluster = LocalCluster(n_workers=int(arg), threads_per_worker=1, processes=True, host="127.0.0.1",
                                        dashboard_address=None, silence_logs=logging.ERROR)
            self.client = Client(self.cluster)
            self.client.register_plugin(_die_with_parent_plugin())
        elif self.kind == "tcp":
            try:
                self.client = Client(arg, timeout=10)
            except OSError as e:
                raise ExecutorError(f"--executor {arg}: no Dask scheduler answers there ({e})") from e
        else:
            self.cluster = slurm_cluster(p)
            self.cluster.scale(jobs=int(p["cluster_jobs"]))
            self.client = Client(self.cluster)

    def submit(self, fn, *args):
        return self.client.submit(fn, *args, pure=False)

    def as_completed(self, futures):
        from distributed import as_completed
        for f, value in as_completed(futures, with_results=True):
            yield f, value

    CLOSE_S = 20  # each of the client and the cluster: a Ctrl-C ends the command promptly whatever Dask waits on

    def close(self):
        """The client, then the cluster this command started, each given CLOSE_S seconds; one that takes longer is
        left (said so on stderr): a LocalCluster's workers die with this process (`_die_with_parent_plugin`), a
        SLURM job with its walltime."""
        for what, part in (("client", self.client), ("cluster", self.cluster)):
            if part is None:
                continue
            try:
                part.close(timeout=self.CLOSE_S)
            except Exception as e:  # a TimeoutError, or a comm already gone
                print(f"the Dask {what} did not close within {self.CLOSE_S} s ({type(e).__name__}: {e}); "
                      "its workers end with this command", file=sys.stderr)


def slurm_cluster(p: dict):
    """The SLURMCluster of the parameters' `cluster_*` keys: one worker process per job running one task at a
    time (one Dask thread), the job's `cluster_cores` booked for that task's torch threads (--threads)."""
    from dask_jobqueue import SLURMCluster
    kw = dict(cores=1, job_cpu=int(p["cluster_cores"]), processes=1, memory=str(p["cluster_memory"]),
              walltime=str(p["cluster_walltime"]), job_name="madri-study")
    if p["cluster_queue"]:
        kw["queue"] = str(p["cluster_queue"])
    return SLURMCluster(**kw)


def make(spec: str, p: dict):
    """The executor an --executor value names (serial: no Dask imported)."""
    return Serial() if parse(spec)[0] == "serial" else Dask(spec, p)


@contextmanager
def running(spec: str, p: dict):
    """The executor `spec` names, stopped whatever happens inside, Ctrl-C included. A Dask executor's workers start
    with Ctrl-C deferred, and no Ctrl-C is lost to a callback of Dask's (`lifetime.CtrlC`)."""
    if parse(spec)[0] == "serial":
        yield Serial()
        return
    from .lifetime import CtrlC
    ex = None
    with CtrlC() as ctrl_c:
        try:
            with ctrl_c.deferred():
                ex = make(spec, p)
            yield ex
        finally:
            ctrl_c.heard()
            if ex is not None:
                ex.close()


def _probe(data_dir: str, results: str) -> dict:
    """On a worker: its host, and whether it sees the dataset and the results folder."""
    import socket
    from pathlib import Path
    return {"host": socket.gethostname(), "data": (Path(data_dir) / "manifest.csv").is_file(),
            "results": Path(results).is_dir() and os.access(results, os.W_OK)}


def check(ex, data_dir: str, results: str, tracking_uri: str) -> list[str]:
    """The workers' hosts; refuses (ExecutorError) when a worker cannot see the dataset or the results folder,
    or when workers on other hosts would write one local MLflow file store."""
    import socket
    if isinstance(ex, Serial):
        return [socket.gethostname()]
    seen = ex.client.run(_probe, str(data_dir), str(results))
    if not seen:
        raise ExecutorError(f"--executor {ex.kind}: the scheduler has no workers")
    for worker, s in seen.items():
        if not s["data"]:
            raise ExecutorError(f"worker {worker} ({s['host']}) cannot see the dataset {data_dir}: workers need it "
                                "on a shared filesystem at the same path")
        if not s["results"]:
            raise ExecutorError(f"worker {worker} ({s['host']}) cannot write the results folder {results}: workers "
                                "need it on a shared filesystem at the same path (MADRI_RESULTS)")
    hosts = sorted({s["host"] for s in seen.values()})
    local_store = tracking_uri.startswith(("sqlite:", "file:")) or "://" not in tracking_uri
    if local_store and (len(hosts) > 1 or hosts[0] != socket.gethostname()):
        raise ExecutorError(f"the MLflow tracking URI {tracking_uri} is a local file store, and workers run on "
                            f"{', '.join(hosts)}: start one tracking server (`make mlflow-server`) and set "
                            "MLFLOW_TRACKING_URI to it on every host")
    return hosts


def device() -> str:
    """The accelerator a task here would use: the CUDA device's name, or cpu."""
    import torch
    return torch.cuda.get_device_name(0) if torch.cuda.is_available() else "cpu"


def run_task(label: str, deps, fn, *, after_failures: bool = False) -> dict:
    """Run `fn()` as a task and return its record: label, status (FINISHED, FAILED, SKIPPED: a task it needs did
    not finish, unless `after_failures`), seconds, host, process, device, the error's last line and what `fn`
    returned (`note`). An exception never escapes: the executor goes on with the tasks that do not need this one."""
    import socket
    import time
    t0 = time.perf_counter()
    rec = {"label": label, "host": socket.gethostname(), "pid": os.getpid(), "device": "", "error": "", "note": ""}
    unfinished = [d["label"] for d in deps if d["status"] != "FINISHED"]
    if unfinished and not after_failures:
        return {**rec, "status": "SKIPPED", "seconds": 0.0, "error": f"{unfinished[0]} did not finish"}
    try:
        rec["device"] = device()
        rec["note"] = fn() or ""
        status = "FINISHED"
    except Exception as e:  # recorded, and said by the caller
        from .stages import error_line
        rec["error"] = error_line(e)
        status = "FAILED"
    return {**rec, "status": status, "seconds": round(time.perf_counter() - t0, 1)}
