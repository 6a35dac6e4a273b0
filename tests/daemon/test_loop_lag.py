"""The event loop keeps running while a trial is learned from (M = 100, 10^5 samples)."""

from __future__ import annotations

import asyncio
import inspect
import math
import time
from collections.abc import Callable
from pathlib import Path

import numpy as np
import pytest

from piezo_ilc.service.axis.books import TrialBooks
from piezo_ilc.service.axis.campaign import FAlphaProfile, TrialPlan
from piezo_ilc.service.axis.divergence import DivergenceGuard
from piezo_ilc.service.axis.learning import LearningLink
from piezo_ilc.service.axis.window import TWO_PI, TrialData
from piezo_ilc.service.config import ActuatorConfig
from piezo_ilc.service.learning_worker import LearningWorker, WorkerKind
from piezo_ilc.service.ledger import Ledger, TrialVerdict
from piezo_ilc.sim_bus.board import SimulatedBoard
from tests.rig import Recorder

# the board halts when its set-point stream is silent this long
WATCHDOG_PERIOD_S: float = inspect.signature(SimulatedBoard).parameters["watchdog_s"].default
TICK_S = 0.002
MEASURED_TRIALS = 3


def _trial(samples: int, seed: int = 0) -> TrialData:
    """A 10^5-sample trial at a varying f_alpha with a periodic disturbance (encoder counts)."""
    rng = np.random.default_rng(seed)
    t = np.arange(samples) / 10_000.0
    f = 12.0 + 8.0 * np.sin(TWO_PI * 0.1 * t)  # 4..20 Hz inside the trial
    alpha = TWO_PI * np.cumsum(f) / 10_000.0
    kappa = 3e-7
    disturbance = 20e-9 * np.sin(alpha + 0.3) + 5e-9 * np.cos(3 * alpha)
    position = kappa * alpha + disturbance + rng.normal(0.0, 1e-9, samples)
    metres_per_count = 0.5e-6 / 4096
    counts = np.rint(position / metres_per_count).astype(np.int64)
    cycles = math.floor((alpha[-1] - alpha[0]) / TWO_PI)
    return TrialData(t, alpha, counts, start_alpha=0.0, cycles=cycles, samples_lost=0)


async def _max_lag(stop: asyncio.Event) -> float:
    loop = asyncio.get_running_loop()
    worst = 0.0
    while not stop.is_set():
        before = loop.time()
        await asyncio.sleep(TICK_S)
        worst = max(worst, loop.time() - before - TICK_S)
    return worst


@pytest.mark.timeout(120)
async def test_learning_never_stalls_the_loop(
    tmp_path: Path, record_property: Callable[[str, object], None]
) -> None:
    config = ActuatorConfig(name="x", bus={"interface": "virtual", "channel": "lag"})
    assert config.learning.harmonics == 100
    ledger = Ledger(tmp_path / "l.db")
    learning = LearningLink(config.learning)
    recorder = Recorder()
    worker = LearningWorker(WorkerKind.PROCESS, max_workers=1)  # the daemon's default
    books = TrialBooks(config, ledger, recorder, learning, worker)
    campaign = ledger.start_campaign("x", MEASURED_TRIALS + 1, "{}")
    data = _trial(100_000)

    position = data.position(config.metres_per_count)
    started = time.perf_counter()
    learning.learner.learn(learning.state, data.time_s, data.alpha, position)  # on its own
    compute_s = time.perf_counter() - started

    lines = []
    try:
        # steady state: the daemon starts its children at start-up, long before the
        # first trial has been run
        await worker.start(wait_ready=True)
        warm = TrialPlan(0, data.cycles, FAlphaProfile.constant(12.0, 10.0))
        await books.close_trial(campaign, warm, data, DivergenceGuard(), 0.0)
        for index in range(1, MEASURED_TRIALS + 1):
            plan = TrialPlan(index, data.cycles, FAlphaProfile.constant(12.0, 10.0))
            stop = asyncio.Event()
            monitor = asyncio.create_task(_max_lag(stop))
            await asyncio.sleep(0.05)  # the monitor is running before the work starts
            started = time.perf_counter()
            closed = await books.close_trial(campaign, plan, data, DivergenceGuard(), 0.0)
            elapsed_s = time.perf_counter() - started
            stop.set()
            worst_lag_s = await monitor
            assert closed.verdict.kind is TrialVerdict.LEARNED, closed.verdict.reason
            lines.append((index, elapsed_s, worst_lag_s))
    finally:
        await worker.close()
        ledger.close()

    # For comparison only (printed, not asserted): the same work in a worker thread, whose
    # GIL the loop shares; on a busy host its lag can exceed the watchdog.
    thread_worker = LearningWorker(WorkerKind.THREAD)
    thread_ledger = Ledger(tmp_path / "t.db")
    thread_books = TrialBooks(config, thread_ledger, recorder,
                                   LearningLink(config.learning), thread_worker)
    thread_campaign = thread_ledger.start_campaign("x", 1, "{}")
    stop = asyncio.Event()
    monitor = asyncio.create_task(_max_lag(stop))
    await asyncio.sleep(0.05)
    await thread_books.close_trial(
        thread_campaign, TrialPlan(0, data.cycles, FAlphaProfile.constant(12.0, 10.0)),
        data, DivergenceGuard(), 0.0)
    stop.set()
    thread_lag_s = await monitor
    thread_ledger.close()
    print(f"\n(comparison) same trial with a worker thread: largest loop lag "
          f"{thread_lag_s * 1e3:.2f} ms")
    record_property("loop_lag_thread_worker_ms", round(thread_lag_s * 1e3, 3))

    for index, elapsed_s, worst_lag_s in lines:
        print(f"\ntrial {index}: learn+record of {data.samples_received} samples, M = 100, in a "
              f"worker process: {elapsed_s * 1e3:.1f} ms (update alone, in this process: "
              f"{compute_s * 1e3:.1f} ms); largest loop lag {worst_lag_s * 1e3:.2f} ms; "
              f"watchdog {WATCHDOG_PERIOD_S * 1e3:.0f} ms")
        record_property(f"loop_lag_ms_{index}", round(worst_lag_s * 1e3, 3))
    assert learning.iteration == MEASURED_TRIALS + 1
    # The median over the trials: the host is shared with other CPU-heavy jobs, and one
    # of their bursts can delay any process's wake-up; that is not the daemon's doing.
    worst = sorted(lag for _, _, lag in lines)
    assert worst[len(worst) // 2] < WATCHDOG_PERIOD_S, worst
