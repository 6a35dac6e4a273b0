"""The learning worker: same result in a process as in this one, refusals cross over."""

from __future__ import annotations

import numpy as np
import pytest

from piezo_ilc.service.axis.window import TWO_PI
from piezo_ilc.service.learning import (
    IncompleteCycleCoverage,
    LearningError,
    RateAwareLearner,
    RateAwareState,
)
from piezo_ilc.service.learning_config import LearningSettings
from piezo_ilc.service.learning_worker import LearningWorker, LearningWorkerError, WorkerKind

F_HZ = 10.0
RATE_HZ = 10_000.0


def _samples(cycles: float) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """A constant-f trial sampled at 10 kHz with a periodic disturbance and noise."""
    rng = np.random.default_rng(1)
    t = np.arange(round(cycles / F_HZ * RATE_HZ)) / RATE_HZ
    alpha = TWO_PI * F_HZ * t
    position = (3e-7 * alpha + 10e-9 * np.sin(alpha) + 2e-9 * np.cos(5 * alpha + 1.0)
                + rng.normal(0.0, 1e-9, t.size))
    return t, alpha, position


@pytest.mark.timeout(120)
@pytest.mark.parametrize("kind", [WorkerKind.PROCESS, WorkerKind.THREAD])
async def test_worker_matches_in_process_learning(kind: WorkerKind) -> None:
    settings = LearningSettings(harmonics=20)
    learner = RateAwareLearner(settings.to_rate_aware_config())
    state = learner.initial_state()
    t, alpha, position = _samples(6.0)
    expected = learner.learn(state, t, alpha, position)
    worker = LearningWorker(kind, max_workers=1)
    try:
        await worker.start(wait_ready=True)
        outcome = await worker.learn(settings, state, t, alpha, position)
        with pytest.raises(IncompleteCycleCoverage):  # the refusal arrives as itself
            await worker.learn(settings, state, *_samples(0.5))
    finally:
        await worker.close()
        await worker.close()  # idempotent
    learned = RateAwareState.from_json(outcome.state_json)
    assert learned.iteration == 1 and learned == expected.state
    assert outcome.metrics == expected.metrics
    assert outcome.notes == expected.notes
    with pytest.raises(LearningWorkerError):
        await worker.learn(settings, state, t, alpha, position)
    assert issubclass(LearningWorkerError, LearningError)
