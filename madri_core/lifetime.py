"""No process outlives the command that started it: a worker process asks the kernel to kill it when its
parent dies (Linux `prctl(PR_SET_PDEATHSIG, SIGKILL)`), so a SIGKILLed command leaves no orphaned pool workers
blocked on a lock. Elsewhere (no prctl) it is a no-op; the workers then end with the pool as usual. And a Ctrl-C
reaches the command whatever it was running (`CtrlC`)."""
from __future__ import annotations

import ctypes
import ctypes.util
import os
import signal
import sys
import threading
from contextlib import contextmanager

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


class CtrlC:
    """A Ctrl-C that no callback can lose. Python drops an exception raised inside a garbage-collector callback (it
    prints "Exception ignored in ..."), and a Dask LocalCluster's scheduler installs one in this process: a
    KeyboardInterrupt that lands there is gone, and the command runs on to its end. Inside `with CtrlC() as ctrl_c:`
    SIGINT raises KeyboardInterrupt and is sent again every `period_s` until `ctrl_c.heard()` (call it where the
    clean-up starts); inside `with ctrl_c.deferred():` (workers starting) it is noted and raised when the block
    ends. Where SIGINT is not Python's default handler (ignored in a background job, or another handler) or this is
    not the main thread, nothing changes."""

    def __init__(self, period_s: float = 0.5):
        self.period_s = period_s
        self.asked = threading.Event()
        self._heard = threading.Event()
        self._deferring = False
        self._previous = None

    def _on_sigint(self, signum, frame):
        self.asked.set()
        if not (self._deferring or self._heard.is_set()):
            raise KeyboardInterrupt

    def _repeat(self) -> None:
        while not self._heard.wait(self.period_s):
            if self.asked.is_set() and not self._deferring:
                os.kill(os.getpid(), signal.SIGINT)

    def heard(self) -> None:
        """The interrupt, or the work's end, reached the clean-up: no more repeats, and no interrupt inside it."""
        self._heard.set()

    @contextmanager
    def deferred(self):
        self._deferring = True
        try:
            yield
        finally:
            self._deferring = False
        if self.asked.is_set():
            raise KeyboardInterrupt

    def __enter__(self) -> "CtrlC":
        if (threading.current_thread() is threading.main_thread()
                and signal.getsignal(signal.SIGINT) is signal.default_int_handler):
            self._previous = signal.signal(signal.SIGINT, self._on_sigint)
            threading.Thread(target=self._repeat, daemon=True, name="madri-ctrl-c").start()
        return self

    def __exit__(self, *exc) -> bool:
        self._heard.set()
        if self._previous is not None:
            signal.signal(signal.SIGINT, self._previous)
        return False
