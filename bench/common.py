"""Shared by the benchmarks: print a table and write results/bench/<name>.csv."""
from __future__ import annotations

import csv
import os
import platform
import sys
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent.parent))
from madri_core import paths  # noqa: E402


def machine() -> dict:
    """The CPU by name and by the vector units torch uses (AVX2, AVX512, AMX...): timings differ by machine."""
    import torch
    name = platform.processor() or platform.machine()
    try:
        name = next(line.split(":", 1)[1].strip() for line in open("/proc/cpuinfo") if line.startswith("model name"))
    except (OSError, StopIteration):
        pass
    return {"cpu": name, "isa": torch.backends.cpu.get_cpu_capability(), "cores": os.cpu_count(),
            "threads": torch.get_num_threads()}


def write_table(name: str, rows: list[dict], keep_others_by: str | None = None) -> Path:
    """Write rows to results/bench/<name>.csv and print them. `keep_others_by`: a column; rows already
    in the file whose value there matches none of the new rows' are kept (a run over some configs
    updates those and leaves the others' measurements)."""
    out = paths.bench_table(name)
    if keep_others_by and out.exists():
        new = {str(r[keep_others_by]) for r in rows}
        with open(out, newline="") as f:
            rows = [r for r in csv.DictReader(f) if r.get(keep_others_by) not in new] + rows
    cols = list(dict.fromkeys(k for r in rows for k in r))
    with paths.atomic_write(out) as tmp, open(tmp, "w", newline="") as f:
        w = csv.DictWriter(f, fieldnames=cols)
        w.writeheader()
        w.writerows(rows)
    widths = {c: max(len(c), *(len(_fmt(r.get(c, ""))) for r in rows)) for c in cols}
    print("\n" + "  ".join(c.rjust(widths[c]) for c in cols))
    for r in rows:
        print("  ".join(_fmt(r.get(c, "")).rjust(widths[c]) for c in cols))
    from madri_core import provenance
    provenance.write_sidecar(out, " ".join(["python", f"bench/{Path(sys.argv[0]).name}", *sys.argv[1:]]))
    print(f"written: {out}")
    return out


def _fmt(v) -> str:
    if isinstance(v, float):
        return f"{v:.4g}"
    return str(v)


def timeit(fn, repeats: int = 3, warmup: int = 1) -> float:
    """Median seconds of fn()."""
    for _ in range(warmup):
        fn()
    ts = []
    for _ in range(repeats):
        t0 = time.perf_counter()
        fn()
        ts.append(time.perf_counter() - t0)
    return sorted(ts)[len(ts) // 2]
