"""Every output location of the project, one function per artefact, and `atomic_write`: nothing else
builds these paths by hand or writes a result in place."""
from __future__ import annotations

import os
import shutil
from contextlib import contextmanager
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent
NOTEBOOKS = ROOT / "notebooks"
PARAMS = ROOT / "params"


@contextmanager
def atomic_write(path: Path):
    """Yields a temporary path beside `path` (same suffix, so writers that go by the extension work;
    a folder when the caller makes one); on success it replaces `path` in one rename, on any error it is
    removed. A step killed half-way never leaves a half-written result under the final name."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(f".{path.stem}.tmp{os.getpid()}{path.suffix}")
    _remove(tmp)
    try:
        try:
            yield tmp
        except OSError as e:  # a refused write (full disk, read-only folder): name the output it was for
            if e.filename is None:
                import re
                code = e.errno or int((re.search(r"errno (\d+)", str(e)) or [0, 0])[1]) or None
                raise OSError(code, os.strerror(code) if code else str(e), str(path)) from e
            raise
        if path.is_dir() and tmp.is_dir():  # a folder cannot be replaced by rename: move the old one aside
            old = path.with_name(f".{path.name}.old{os.getpid()}")
            os.replace(path, old)
            os.replace(tmp, path)
            shutil.rmtree(old, ignore_errors=True)
        else:
            os.replace(tmp, path)
    finally:
        _remove(tmp)


class RunLocked(RuntimeError):
    """Another live process holds the run's lock."""


@contextmanager
def run_lock(name: str, what: str = "run"):
    """One process at a time per results/<name>/: an exclusive flock on results/<name>/.lock, which holds
    the holder's pid, host and command. The kernel drops a flock when its process dies, so a lock left by a
    killed run is taken over (and said so); a live holder stops the second run with its pid. Yields the
    dead holder's record when one was taken over, else None."""
    import fcntl
    import json
    import socket
    import sys
    import time
    folder = run_dir(name)
    folder.mkdir(parents=True, exist_ok=True)
    path = folder / ".lock"
    fd = os.open(path, os.O_RDWR | os.O_CREAT, 0o644)
    try:
        try:
            fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
        except BlockingIOError:
            holder = _read_lock(path)
            raise RunLocked(f"{folder} is in use by {holder.get('what', 'a run')} of pid {holder.get('pid', '?')} "
                            f"on {holder.get('host', '?')} since {holder.get('since', '?')} "
                            f"({holder.get('command', '?')}); wait for it to finish or stop it") from None
        old = _read_lock(path)
        taken_over = old if old.get("pid") and old.get("pid") != os.getpid() else None
        if taken_over:
            print(f"{folder}: took over the lock of pid {old['pid']} ({old.get('what', 'a run')} since "
                  f"{old.get('since', '?')}), which ended without releasing it (killed?)", file=sys.stderr)
        info = {"pid": os.getpid(), "host": socket.gethostname(), "what": what,
                "since": time.strftime("%Y-%m-%d %H:%M:%S"), "command": " ".join(sys.argv)}
        os.ftruncate(fd, 0)
        os.pwrite(fd, json.dumps(info).encode(), 0)
        try:
            yield taken_over
        finally:
            os.ftruncate(fd, 0)  # released cleanly: an empty lock file is no one's
    finally:
        os.close(fd)  # closing the descriptor drops the flock


def _read_lock(path: Path) -> dict:
    import json
    try:
        return json.loads(Path(path).read_text() or "{}")
    except (OSError, ValueError):
        return {}


def _remove(p: Path) -> None:
    if p.is_dir():
        shutil.rmtree(p, ignore_errors=True)
    elif p.exists():
        p.unlink()


def data_dir() -> Path:
    """Where generated datasets live (`MADRI_DATA` overrides)."""
    return Path(os.environ.get("MADRI_DATA", ROOT / "data")).resolve()


def results_dir() -> Path:
    """Where run outputs live (`MADRI_RESULTS` overrides)."""
    return Path(os.environ.get("MADRI_RESULTS", ROOT / "results")).resolve()


def sim_dataset(profile: str, seed: int = 0) -> Path:
    return data_dir() / f"sim_{profile}_seed{seed}"


def notebook_source(notebook: str) -> Path:
    return NOTEBOOKS / notebook


def params_file(name: str) -> Path:
    return PARAMS / name


# ---------------------------------------------------------------- one run: results/<name>/
def run_dir(name: str) -> Path:
    """results/<params name>/: executed notebooks, figures, tables of one run."""
    return results_dir() / name


def executed_notebook(name: str, notebook: str) -> Path:
    return run_dir(name) / Path(notebook).name


def recorded(name: str, notebook: str) -> Path:
    """The values an executed notebook records (JSON beside it): what tests and later notebooks read."""
    return executed_notebook(name, notebook).with_suffix(".json")


def metrics_csv(name: str) -> Path:
    """Every model's metrics of the run (notebook 05)."""
    return run_dir(name) / "metrics.csv"


def timings_csv(name: str) -> Path:
    return run_dir(name) / "timings.csv"


def figure(name: str, filename: str) -> Path:
    """A figure of the comparison: roc.png, error_traces.png, kde.png."""
    return run_dir(name) / filename


def finetune_dir(name: str) -> Path:
    """Checkpoints of the fine-tuned backbone: last.pt (resumable), best.pt (used for extraction)."""
    return run_dir(name) / "finetune"


def checkpoint(name: str, which: str = "best") -> Path:
    """finetune/best.pt (the weights extraction uses) or finetune/last.pt (resumable)."""
    return checkpoint_in(finetune_dir(name), which)


def checkpoint_in(folder: Path, which: str = "best") -> Path:
    """best.pt or last.pt in a fine-tuning folder (finetune.fit writes both)."""
    if which not in ("best", "last"):
        raise ValueError(f"checkpoint is 'best' or 'last', not {which!r}")
    return Path(folder) / f"{which}.pt"


def grammar_file(name: str) -> Path:
    return finetune_dir(name) / "grammar.json"


def finetune_figure(name: str, filename: str) -> Path:
    """confusion.png, timelines.png."""
    return finetune_dir(name) / filename


def model_dir(name: str, model: str) -> Path:
    """One detector's outputs: detector/ (detector.json, weights.safetensors[, pipeline.skops]), scores.parquet,
    metrics.csv."""
    return run_dir(name) / "models" / model


def detector_file(name: str, model: str) -> Path:
    return model_dir(name, model) / "detector"


def scores_file(name: str, model: str) -> Path:
    return model_dir(name, model) / "scores.parquet"


def model_metrics(name: str, model: str) -> Path:
    return model_dir(name, model) / "metrics.csv"


# ---------------------------------------------------------------- live monitoring
def bundle_dir(name: str, model: str) -> Path:
    """A shippable detector bundle (`export`): bundle.json + safetensors, nothing else."""
    return run_dir(name) / "bundles" / model


def monitor_dir(name: str, recording: str) -> Path:
    """One monitored recording: decisions.jsonl, frames.csv, timeline.png."""
    return run_dir(name) / "monitor" / recording


def enrolment_file(name: str, bundle: str, operator: str) -> Path:
    """An operator's enrolment for one bundle of run `name` (`enrol`; JSON)."""
    return run_dir(name) / "enrolments" / bundle / f"{operator}.json"


# ---------------------------------------------------------------- caches, benchmarks, MLflow
def cache_dir(kind: str) -> Path:
    """results/cache/<kind>/: derived data keyed by its inputs (clip tables, features)."""
    return results_dir() / "cache" / kind


def clip_table_cache(key: str) -> Path:
    """A clip table's folder: clips.parquet, blocks.npz, issues.csv, done."""
    return cache_dir("clip_table") / key


def feature_cache(key: str) -> Path:
    return cache_dir("features") / f"{key}.npz"


def feature_shard(cache: Path, rank: int, world: int) -> Path:
    """One torchrun rank's part of a feature cache file."""
    return cache.with_name(f"{cache.stem}.shard{rank}of{world}.npz")


def bench_dir() -> Path:
    return results_dir() / "bench"


def bench_table(name: str) -> Path:
    return bench_dir() / f"{name}.csv"


def mlflow_db() -> Path:
    return results_dir() / "mlflow.db"


def mlflow_artifacts() -> Path:
    return results_dir() / "mlartifacts"
