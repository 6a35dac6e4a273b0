"""A reproducible "ordinary lab PC" load: N busy processes at the caller's priority.

``busy_load(n)`` starts ``n`` processes that spin (pure Python, no I/O) at the same nice
level as the caller, and stops them on exit; the default is 2 × the cores, so the daemon
under test competes with twice as many runnable tasks as there are cores (load average
>= 2 × cores after a few seconds). ``python -m tests.load [N] [SECONDS]`` runs it alone.
"""

from __future__ import annotations

import contextlib
import multiprocessing
import os
import sys
import time
from collections.abc import Iterator

# A spinner checks its parent this often: it never outlives a test run that was killed.
PARENT_CHECK_S = 1.0


def _spin(parent: int) -> None:
    next_check = time.monotonic() + PARENT_CHECK_S
    x = 0
    while True:
        x = (x * 1103515245 + 12345) & 0xFFFFFFFF
        if time.monotonic() >= next_check:
            if os.getppid() != parent:
                return
            next_check += PARENT_CHECK_S


def default_processes() -> int:
    return 2 * (os.cpu_count() or 1)


@contextlib.contextmanager
def busy_load(processes: int | None = None) -> Iterator[int]:
    """``processes`` spinning processes (default 2 × cores) while the block runs."""
    count = default_processes() if processes is None else processes
    context = multiprocessing.get_context("spawn")  # no copy of the caller's threads
    workers = [context.Process(target=_spin, args=(os.getpid(),), daemon=True)
               for _ in range(count)]
    for worker in workers:
        worker.start()
    try:
        yield count
    finally:
        for worker in workers:
            worker.terminate()
        for worker in workers:
            worker.join(5.0)


def load_average() -> float:
    """The 1-minute load average (nan where the platform has none)."""
    try:
        return os.getloadavg()[0]
    except OSError:
        return float("nan")


if __name__ == "__main__":
    n = int(sys.argv[1]) if len(sys.argv) > 1 else default_processes()
    seconds = float(sys.argv[2]) if len(sys.argv) > 2 else 60.0
    with busy_load(n):
        time.sleep(seconds)
