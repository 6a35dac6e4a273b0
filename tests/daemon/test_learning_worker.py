"""The learning worker: same result in a process as in this one, refusals cross over."""

from __future__ import annotations

import numpy as np
import pytest

from piezo_ilc.service.axis.window import TWO_PI
from piezo_ilc.service.learning import (
    IncompleteCycleCoverage,
    Learner,
    LearningError,
    LearningState,
)
from piezo_ilc.service.learning_config import LearningSettings
from piezo_ilc.service.learning_worker import LearningWorker, LearningWorkerError, WorkerKind


def _samples(cycles: float, n: int = 20_000) -> tuple[np.ndarray, np.ndarray]:
    rng = np.random.default_rng(1)
    alpha = np.sort(rng.uniform(0.0, TWO_PI * cycles, n))  # non-equidistant
    position = 3e-7 * alpha + 10e-9 * np.sin(alpha) + 2e-9 * np.cos(5 * alpha + 1.0)
    return alpha, position


@pytest.mark.timeout(120)
@pytest.mark.parametrize("kind", [WorkerKind.PROCESS, WorkerKind.THREAD])
async def test_worker_matches_in_process_learning(kind: WorkerKind) -> None:
    settings = LearningSettings(harmonics=20)
    learner = Learner(settings.to_config())
    state = learner.initial_state()
    alpha, position = _samples(3.0)
    expected = learner.learn(state, alpha, position)
    worker = LearningWorker(kind, max_workers=1)
    try:
        await worker.start(wait_ready=True)
        outcome = await worker.learn(settings, state, alpha, position)
        with pytest.raises(IncompleteCycleCoverage):  # the refusal arrives as itself
            short_alpha, short_position = _samples(0.5)
            await worker.learn(settings, state, short_alpha, short_position)
    finally:
        await worker.close()
        await worker.close()  # idempotent
    learned = LearningState.from_json(outcome.state_json)
    assert learned.iteration == 1
    np.testing.assert_allclose(learned.theta_u, expected.state.theta_u, rtol=1e-12, atol=1e-18)
    assert outcome.metrics == expected.metrics
    with pytest.raises(LearningWorkerError):
        await worker.learn(settings, state, alpha, position)
    assert issubclass(LearningWorkerError, LearningError)
