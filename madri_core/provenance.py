"""Where a result comes from: the commit of the code, the machine, the simulator version of the data.

Every dataset's `dataset.json` and every results folder's `provenance.json` carry such a stamp;
`madri report-docs` prints it above each table it renders, so a number is never shown without the
simulator, the commit and the machine that produced it."""
from __future__ import annotations

import json
import os
import platform
import subprocess
import sys
import time
from functools import lru_cache
from pathlib import Path

from . import __version__

ROOT = Path(__file__).resolve().parent.parent
PROVENANCE = "provenance.json"


@lru_cache(maxsize=None)
def commit() -> str:
    """The checkout's commit (12 hex digits), `+dirty` when tracked files differ from it; "unknown" outside git."""
    def git(*args: str) -> str:
        return subprocess.run(["git", "-C", str(ROOT), *args], capture_output=True, text=True, timeout=20,
                              check=True).stdout.strip()
    try:
        sha = git("rev-parse", "--short=12", "HEAD")
        dirty = git("status", "--porcelain", "--untracked-files=no")
    except (OSError, subprocess.SubprocessError):
        return "unknown"
    return sha + ("+dirty" if dirty else "")


@lru_cache(maxsize=None)
def machine() -> str:
    """A short description of this machine: CPU model, cores, memory, and the GPU when torch sees one."""
    cpu = platform.processor() or platform.machine()
    try:
        for line in Path("/proc/cpuinfo").read_text().splitlines():
            if line.startswith("model name"):
                cpu = line.split(":", 1)[1].strip()
                break
    except OSError:
        pass
    mem = ""
    try:
        kb = next(int(line.split()[1]) for line in Path("/proc/meminfo").read_text().splitlines()
                  if line.startswith("MemTotal"))
        mem = f", {kb / 2**20:.0f} GiB"
    except (OSError, StopIteration, ValueError):
        pass
    gpu = ""
    if "torch" in sys.modules:
        import torch
        if torch.cuda.is_available():
            gpu = f", {torch.cuda.get_device_name(0)}"
    return f"{cpu}, {os.cpu_count()} cores{mem}{gpu}"


def stamp(command: str, **extra) -> dict:
    """The provenance of a result made now by `command`."""
    return {"madri": __version__, "commit": commit(), "date": time.strftime("%Y-%m-%d"),
            "machine": machine(), "command": command, **extra}


def dataset_stamp(root: Path) -> dict:
    """{simulator, dataset_commit, dataset_profile, dataset_seed} from a simulated dataset's dataset.json ({} for
    recordings of a real cell)."""
    try:
        ident = json.loads((Path(root) / "dataset.json").read_text())
    except (OSError, ValueError):
        return {}
    if not isinstance(ident, dict) or "generator" not in ident:
        return {}
    return {"simulator": str(ident["generator"]), "dataset_commit": str(ident.get("commit", "unknown")),
            "dataset_profile": str(ident.get("profile", "")), "dataset_seed": str(ident.get("seed", ""))}


def dataset_identity(root: Path) -> str:
    """What a dataset's outputs depend on, as a hash: a simulated dataset's `dataset.json` (the simulator version,
    profile, seed and options; not the commit that ran it: the same version makes the same data), else its
    `manifest.csv` (recordings of a real cell: another recording list is another dataset); "" when neither is
    there yet."""
    import hashlib
    root = Path(root)
    try:
        doc = json.loads((root / "dataset.json").read_text())
        if isinstance(doc, dict) and "generator" in doc:
            doc.pop("commit", None)
            return "sim:" + hashlib.sha256(json.dumps(doc, sort_keys=True).encode()).hexdigest()[:16]
    except (OSError, ValueError):
        pass
    try:
        return "manifest:" + hashlib.sha256((root / "manifest.csv").read_bytes()).hexdigest()[:16]
    except OSError:
        return ""


def write(folder: Path, command: str, data_root: Path | None = None, **extra) -> Path:
    """Write `folder/provenance.json` (atomically) for a result made by `command` on the data at `data_root`."""
    from . import paths
    record = stamp(command, **(dataset_stamp(data_root) if data_root else {}), **extra)
    out = Path(folder) / PROVENANCE
    with paths.atomic_write(out) as tmp:
        tmp.write_text(json.dumps(record, indent=1))
    return out


def update(folder: Path, command: str, **extra) -> Path:
    """Record in `folder/provenance.json` that `command` re-ran part of the result (its commit, date, machine):
    the stamp then names both. A folder without a provenance gets one from this command alone."""
    from . import paths
    record = read(folder)
    if not record:
        return write(folder, command, **extra)
    record.setdefault("updates", []).append(stamp(command, **extra))
    out = Path(folder) / PROVENANCE
    with paths.atomic_write(out) as tmp:
        tmp.write_text(json.dumps(record, indent=1))
    return out


def read(folder: Path) -> dict:
    """`folder/provenance.json`, or {} when there is none."""
    return _read(Path(folder) / PROVENANCE)


def sidecar(path: Path) -> Path:
    """The provenance file beside one result file: `<stem>.provenance.json`."""
    return Path(path).with_name(Path(path).stem + ".provenance.json")


def write_sidecar(path: Path, command: str, **extra) -> Path:
    """Write the provenance of the result file `path` beside it (atomically)."""
    from . import paths
    out = sidecar(path)
    with paths.atomic_write(out) as tmp:
        tmp.write_text(json.dumps(stamp(command, **extra), indent=1))
    return out


def read_sidecar(path: Path) -> dict:
    return _read(sidecar(path))


def _read(path: Path) -> dict:
    try:
        record = json.loads(path.read_text())
    except (OSError, ValueError):
        return {}
    return record if isinstance(record, dict) else {}
