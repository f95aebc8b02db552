"""No process outlives the command that started it: a worker process asks the kernel to kill it when its
parent dies (Linux `prctl(PR_SET_PDEATHSIG, SIGKILL)`), so a SIGKILLed command leaves no orphaned pool workers
blocked on a lock. Elsewhere (no prctl) it is a no-op; the workers then end with the pool as usual."""
from __future__ import annotations

import ctypes
import ctypes.util
import os
import signal
import sys

PR_SET_PDEATHSIG = 1


def die_with_parent(parent_pid: int) -> None:
    """For a worker process (a pool's `initializer`): SIGKILL when the parent dies; gone at once if the parent
    already died between the fork and this call (the worker was handed to init)."""
    if not sys.platform.startswith("linux"):
        return
    libc = ctypes.CDLL(ctypes.util.find_library("c") or "libc.so.6", use_errno=True)
    if libc.prctl(PR_SET_PDEATHSIG, signal.SIGKILL, 0, 0, 0) != 0:
        return  # not permitted here: the pool's own shutdown still ends the worker
    if os.getppid() != parent_pid:
        os._exit(1)
