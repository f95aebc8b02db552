"""The fault-injection harness: run a command, SIGKILL it (its whole process group: notebook kernels and
worker processes die with it) a seeded random delay after a condition holds, and let the test re-run it.

    killed = kill_after(cmd, env, when=lambda out: (root / "x").exists(), delay=(0.5, 3.0), seed=1)

`when` sees the output so far (stdout and stderr together) and is polled every 50 ms; the delay is drawn
from `random.Random(seed)`, so a failing kill is replayed by its seed."""
from __future__ import annotations

import os
import random
import signal
import subprocess
import threading
import time
from dataclasses import dataclass


@dataclass
class Killed:
    output: str            # what the command printed before it died
    killed: bool           # False: it finished before the kill came (the test should say that is wrong)
    after_s: float         # seconds from the start to the kill
    delay_s: float         # the drawn delay after the condition held


def kill_after(cmd, env=None, when=lambda out: True, delay=(0.0, 1.0), seed=0, timeout=600, cwd=None) -> Killed:
    rng = random.Random(seed)
    wait = rng.uniform(*delay)
    proc = subprocess.Popen(cmd, env=env, cwd=cwd, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True,
                            start_new_session=True)
    out: list[str] = []
    reader = threading.Thread(target=lambda: out.extend(iter(proc.stdout.readline, "")), daemon=True)
    reader.start()
    t0 = time.monotonic()
    fire_at = None
    try:
        while proc.poll() is None:
            now = time.monotonic()
            if now - t0 > timeout:
                raise TimeoutError(f"{cmd}: the kill condition never held in {timeout} s:\n{''.join(out)[-2000:]}")
            if fire_at is None and when("".join(out)):
                fire_at = now + wait
            if fire_at is not None and now >= fire_at:
                os.killpg(proc.pid, signal.SIGKILL)
                proc.wait()
                reader.join(5)
                return Killed("".join(out), True, now - t0, wait)
            time.sleep(0.05)
    finally:
        if proc.poll() is None:
            os.killpg(proc.pid, signal.SIGKILL)
            proc.wait()
    reader.join(5)
    return Killed("".join(out), False, time.monotonic() - t0, wait)

