"""What the machine can hold: memory checked before a step allocates in proportion to its input.

A step whose memory grows with its input (a bag's samples, every clip's pixels held for training) asks
`require_memory` first, with what it is about to allocate; an input too large for the machine then stops with
a `ResourceError` naming the file, the need and what is free, before anything is read or written. Steps that
stream (video decoding, extraction, scoring) hold a bounded amount whatever the input's length and ask nothing.

Free memory is the least of the kernel's MemAvailable, the cgroup's limit less its usage (a container, a CI
job, a Slurm allocation) and `MADRI_MEMORY_LIMIT` (bytes, or with a K/M/G/T suffix) when set."""
from __future__ import annotations

import os
from pathlib import Path

GIB = 1024 ** 3
# a step may take at most this share of what is free: the rest is the interpreter, torch and the OS's cache
SHARE = 0.8


class ResourceError(RuntimeError):
    """An input needs more memory than the machine has free (nothing was allocated yet)."""


def _bytes(text: str) -> int:
    t = text.strip().upper().removesuffix("B").removesuffix("I")
    mult = {"K": 1024, "M": 1024 ** 2, "G": GIB, "T": 1024 ** 4}
    try:
        return int(float(t[:-1]) * mult[t[-1]]) if t and t[-1] in mult else int(float(t))
    except ValueError:
        raise ResourceError(f"MADRI_MEMORY_LIMIT={text!r} is not a size (bytes, or a number with K, M, G or T)") from None


def _read(path: str) -> str | None:
    try:
        return Path(path).read_text().strip()
    except OSError:
        return None


def _cgroup_free() -> int | None:
    """The cgroup's memory limit less its usage (v2, then v1); None without a limit."""
    for limit_f, usage_f in (("/sys/fs/cgroup/memory.max", "/sys/fs/cgroup/memory.current"),
                             ("/sys/fs/cgroup/memory/memory.limit_in_bytes", "/sys/fs/cgroup/memory/memory.usage_in_bytes")):
        limit, usage = _read(limit_f), _read(usage_f)
        if limit is None or usage is None or not limit.isdigit() or not usage.isdigit():
            continue
        if int(limit) >= 1 << 60:  # v1's "no limit" is a huge number
            return None
        return max(int(limit) - int(usage), 0)
    return None


def available_memory() -> tuple[int, str]:
    """(bytes free for this process, where that figure comes from)."""
    found = []
    text = _read("/proc/meminfo") or ""
    for line in text.splitlines():
        if line.startswith("MemAvailable:"):
            found.append((int(line.split()[1]) * 1024, "MemAvailable"))
    cg = _cgroup_free()
    if cg is not None:
        found.append((cg, "the cgroup's memory limit"))
    if os.environ.get("MADRI_MEMORY_LIMIT"):
        found.append((_bytes(os.environ["MADRI_MEMORY_LIMIT"]), "MADRI_MEMORY_LIMIT"))
    if not found:  # not Linux: the physical memory
        try:
            found.append((os.sysconf("SC_PAGE_SIZE") * os.sysconf("SC_PHYS_PAGES"), "physical memory"))
        except (ValueError, OSError, AttributeError):
            return 1 << 62, "unknown"
    return min(found)


def human(n: float) -> str:
    for unit, size in (("GiB", GIB), ("MiB", 1024 ** 2), ("KiB", 1024)):
        if n >= size:
            return f"{n / size:.1f} {unit}"
    return f"{int(n)} B"


def require_memory(need: int, file: Path | str, what: str, fix: str) -> None:
    """Stop with a ResourceError when `need` bytes exceed SHARE of the free memory."""
    free, source = available_memory()
    if need > SHARE * free:
        raise ResourceError(f"{file}: {what} needs {human(need)} of memory, more than {SHARE:.0%} of the "
                            f"{human(free)} free here ({source}); nothing was read. {fix}")
