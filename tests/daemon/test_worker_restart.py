"""A dead learning process is logged with its cause and replaced after a bounded,
doubling backoff; the backoff resets once an update comes back (issue 18)."""

from __future__ import annotations

import asyncio
import logging

import numpy as np
import pytest

from piezo_ilc.service import learning_worker
from piezo_ilc.service.axis.window import TWO_PI
from piezo_ilc.service.learning import RateAwareLearner
from piezo_ilc.service.learning_config import LearningSettings
from piezo_ilc.service.learning_worker import LearningWorker, LearningWorkerError, WorkerKind
from tests.daemon.worker_faults import die_in_child

BACKOFF_S = 0.3


def _samples() -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    t = np.arange(6000) / 10_000.0
    alpha = TWO_PI * 10.0 * t
    rng = np.random.default_rng(0)
    return t, alpha, 3e-7 * alpha + 5e-9 * np.sin(alpha) + rng.normal(0, 1e-9, t.size)


@pytest.mark.timeout(120)
async def test_a_dead_worker_is_logged_and_restarted_after_a_backoff(
    monkeypatch: pytest.MonkeyPatch, caplog: pytest.LogCaptureFixture,
) -> None:
    caplog.set_level(logging.WARNING, logger="piezo_ilc.service.learning_worker")
    settings = LearningSettings(harmonics=10)
    state = RateAwareLearner(settings.to_rate_aware_config()).initial_state()
    worker = LearningWorker(WorkerKind.PROCESS, max_workers=1, restart_backoff_s=BACKOFF_S,
                            max_restart_backoff_s=2 * BACKOFF_S)
    try:
        monkeypatch.setattr(learning_worker, "learn_once", die_in_child)
        with pytest.raises(LearningWorkerError, match="the learning process died"):
            await worker.learn(settings, state, *_samples())
        deaths = [r for r in caplog.records if r.getMessage() == "learning process died"]
        assert len(deaths) == 1
        cause = deaths[0].cause  # type: ignore[attr-defined]
        print(f"\nlogged cause: {cause}")
        assert "terminated abruptly" in cause
        assert "__main__" in deaths[0].hint  # type: ignore[attr-defined]
        # within the backoff: refused at once, naming the death, no new child started
        with pytest.raises(LearningWorkerError, match=r"restarted in \d"):
            await worker.learn(settings, state, *_samples())
        assert worker.restarts == 0
        await asyncio.sleep(BACKOFF_S * 1.2)
        with pytest.raises(LearningWorkerError, match=r"2 in a row; restarted in 0.6 s"):
            await worker.learn(settings, state, *_samples())  # dies again: doubled
        assert worker.restarts == 1 and worker.deaths == 2
        monkeypatch.undo()  # the child can learn again
        await asyncio.sleep(2 * BACKOFF_S * 1.2)
        outcome = await worker.learn(settings, state, *_samples())
        assert outcome.metrics is not None
        assert worker.deaths == 0 and worker.restarts == 2
    finally:
        await worker.close()
