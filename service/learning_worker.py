"""Where a learning update runs: a worker process (default) or a worker thread.

A worker *thread* keeps the event loop responsive only as long as it gets the GIL back
quickly; numpy calls that hold the GIL while the thread is preempted by a busy host stall
the loop for as long as the OS keeps the thread off the CPU, long enough to trip a
board's 100 ms set-point watchdog. A worker *process* has its own GIL, so the loop only
ever waits for the OS. Each child keeps the learners it built (keyed by the settings'
JSON), so a trial costs one pickled copy of its samples each way, not a Learner rebuild.
"""

from __future__ import annotations

import asyncio
import functools
import logging
import multiprocessing
import os
import signal
import threading
import time
from concurrent.futures import Executor, ProcessPoolExecutor
from concurrent.futures.process import BrokenProcessPool
from dataclasses import dataclass
from enum import StrEnum

import numpy as np
import numpy.typing as npt

from piezo_ilc.service.learning import (
    LearningError,
    RateAwareLearner,
    RateAwareState,
    TrialMetrics,
)
from piezo_ilc.service.learning_config import LearningSettings
from piezo_ilc.service.timeouts import LEARNING_SHUTDOWN_TIMEOUT_S, ORPHAN_POLL_S

log = logging.getLogger(__name__)

# A dead learning process is replaced by a fresh one, but not at once after a death: a
# child that dies at start-up (a script without the __main__ guard re-runs itself in every
# spawned child) would be respawned per trial. The wait doubles per death in a row, up to
# the maximum, and resets after an update that came back.
RESTART_BACKOFF_S = 1.0
MAX_RESTART_BACKOFF_S = 60.0
EMBEDDING_HINT = (
    "a script that embeds the daemon needs the `if __name__ == '__main__':` guard, or "
    "learning_worker = 'thread'"
)

class WorkerKind(StrEnum):
    PROCESS = "process"
    THREAD = "thread"


class LearningWorkerError(LearningError):
    """The worker itself failed (a child process died); the trial is not learned from."""


@dataclass(frozen=True)
class WorkerOutcome:
    """What comes back from one update: the new state (JSON), the trial's metrics, whether
    a knot was limited to the voltage range, and what the learner says it refused or
    shrank (in words)."""

    state_json: str
    metrics: TrialMetrics
    limited: bool
    notes: tuple[str, ...]


@functools.lru_cache(maxsize=8)
def _learner(settings_json: str) -> RateAwareLearner:
    settings = LearningSettings.model_validate_json(settings_json)
    return RateAwareLearner(settings.to_rate_aware_config())


def learn_once(
    settings_json: str,
    state_json: str,
    time_s: npt.NDArray[np.float64],
    alpha: npt.NDArray[np.float64],
    position: npt.NDArray[np.float64],
) -> WorkerOutcome:
    """One update, from picklable arguments (runs in the child process or thread)."""
    learner = _learner(settings_json)
    state = RateAwareState.from_json(state_json, learner.config)
    outcome = learner.learn(state, time_s, alpha, position)
    return WorkerOutcome(
        outcome.state.to_json(), outcome.metrics, bool(outcome.limited), outcome.notes
    )


def _exit_with_parent(parent_pid: int) -> None:
    # A child blocked on the pool's queue never sees EOF when the daemon is killed (its
    # siblings hold the queue's write end too), so it watches for being orphaned.
    while os.getppid() == parent_pid:
        time.sleep(ORPHAN_POLL_S)
    os._exit(0)


def _child_init(parent_pid: int) -> None:
    """Child initializer: follow the parent's death; import the learning core now."""
    # Ctrl-C in a terminal signals the whole process group: the daemon stops its pool
    # itself, a child must not die mid-update with a KeyboardInterrupt traceback.
    signal.signal(signal.SIGINT, signal.SIG_IGN)
    threading.Thread(target=_exit_with_parent, args=(parent_pid,), daemon=True).start()
    _learner(LearningSettings().model_dump_json())


def _ready() -> None:
    """No-op task: its submission starts the pool's processes."""


def _exit_codes(pool: Executor | None) -> list[int]:
    """Exit codes of a broken pool's dead children, as far as the pool still knows them
    (``_processes`` is the executor's own record; absent, nothing is said)."""
    processes = getattr(pool, "_processes", None) or {}
    codes = [getattr(process, "exitcode", None) for process in list(processes.values())]
    return [int(code) for code in codes if code is not None]


class LearningWorker:
    """Runs ``learn_once`` off the event loop; ``close()`` is idempotent."""

    def __init__(
        self,
        kind: WorkerKind = WorkerKind.PROCESS,
        max_workers: int = 2,
        restart_backoff_s: float = RESTART_BACKOFF_S,
        max_restart_backoff_s: float = MAX_RESTART_BACKOFF_S,
    ) -> None:
        self.kind = kind
        self.max_workers = max(1, max_workers)
        self._pool: Executor | None = None
        self._closed = False
        self._restart_backoff_s = restart_backoff_s
        self._max_restart_backoff_s = max_restart_backoff_s
        self.deaths = 0  # of the learning process, in a row (0 after an update came back)
        self.restarts = 0  # pools started again after a death, in all
        self._restart_at = 0.0  # time.monotonic() from which a new pool may start
        self._last_death: str | None = None

    def _executor(self) -> Executor | None:
        if self.kind is WorkerKind.THREAD:
            return None  # the loop's default thread pool
        if self._pool is None:
            # spawn, not fork: the daemon has CAN reader threads a forked child would copy
            self._pool = ProcessPoolExecutor(
                max_workers=self.max_workers,
                mp_context=multiprocessing.get_context("spawn"),
                initializer=_child_init,
                initargs=(os.getpid(),),
            )
        return self._pool

    async def start(self, wait_ready: bool = False) -> None:
        """Start the children now (they import while the first trial runs).

        Submitting to a fresh pool starts its processes in the submitting thread, so the
        first submission is made from a worker thread, never from the event loop. With
        ``wait_ready``, return once a child has finished its start-up.
        """
        if self._closed:
            raise LearningWorkerError("the learning worker is closed")
        pool = self._executor()
        if pool is not None:
            ready = await asyncio.to_thread(pool.submit, _ready)
            if wait_ready:
                try:
                    await asyncio.wrap_future(ready)
                except BrokenProcessPool as exc:
                    self._pool = None
                    raise LearningWorkerError(
                        f"the learning process did not start: {exc} ({EMBEDDING_HINT})"
                    ) from exc

    async def learn(
        self,
        settings: LearningSettings,
        state: RateAwareState,
        time_s: npt.NDArray[np.float64],
        alpha: npt.NDArray[np.float64],
        position: npt.NDArray[np.float64],
    ) -> WorkerOutcome:
        """One update; raises the learning core's ``LearningError`` subclasses."""
        if self._closed:
            raise LearningWorkerError("the learning worker is closed")
        loop = asyncio.get_running_loop()
        args = (settings.model_dump_json(), state.to_json(), time_s, alpha, position)
        executor = self._restarted_executor()
        try:
            outcome = await loop.run_in_executor(executor, learn_once, *args)
        except BrokenProcessPool as exc:
            raise self._died(exc) from exc
        self.deaths = 0
        return outcome

    def _restarted_executor(self) -> Executor | None:
        """The executor, a new pool after a death once its backoff has passed
        (LearningWorkerError, naming the death, until then)."""
        if self.kind is WorkerKind.PROCESS and self._pool is None and self.deaths > 0:
            wait_s = self._restart_at - time.monotonic()
            if wait_s > 0.0:
                raise LearningWorkerError(
                    f"the learning process died ({self.deaths} in a row, last: "
                    f"{self._last_death}); it is restarted in {wait_s:.1f} s"
                )
            self.restarts += 1
            log.warning("learning process restarted",
                        extra={"deaths_in_a_row": self.deaths, "restarts": self.restarts})
        return self._executor()

    def _died(self, exc: BrokenProcessPool) -> LearningWorkerError:
        """Log a child's death with its cause, drop the pool, set the backoff."""
        pool, self._pool = self._pool, None  # a fresh pool once the backoff has passed
        self.deaths += 1
        backoff_s = min(self._max_restart_backoff_s,
                        self._restart_backoff_s * 2.0 ** (self.deaths - 1))
        self._restart_at = time.monotonic() + backoff_s
        exit_codes = _exit_codes(pool)
        cause = f"{exc}" + (f" (exit codes {exit_codes})" if exit_codes else "")
        if exc.__cause__ is not None:
            cause += f"; in the child: {str(exc.__cause__).strip()[-500:]}"
        self._last_death = cause
        log.error(
            "learning process died",
            extra={"cause": cause, "deaths_in_a_row": self.deaths,
                   "restart_in_s": backoff_s, "hint": EMBEDDING_HINT},
        )
        if pool is not None:
            pool.shutdown(wait=False, cancel_futures=True)
        return LearningWorkerError(
            f"the learning process died: {cause} ({self.deaths} in a row; restarted in "
            f"{backoff_s:g} s; {EMBEDDING_HINT})"
        )

    async def close(self) -> None:
        """Shut the pool down (waits briefly for a child still learning)."""
        self._closed = True
        pool, self._pool = self._pool, None
        if pool is not None:
            try:
                await asyncio.wait_for(
                    asyncio.to_thread(pool.shutdown, wait=True, cancel_futures=True),
                    LEARNING_SHUTDOWN_TIMEOUT_S,
                )
            except TimeoutError:
                # the child finishes its update and exits on its own; stopping goes on
                log.warning(
                    "learning process still busy at shutdown",
                    extra={"waited_s": LEARNING_SHUTDOWN_TIMEOUT_S},
                )
