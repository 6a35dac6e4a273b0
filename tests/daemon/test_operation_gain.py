"""Operation windows learn with a fraction of the campaign's gamma."""

from __future__ import annotations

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
from tests.rig import Recorder


def _trial(samples: int = 50_000, f_hz: float = 10.0) -> TrialData:
    rng = np.random.default_rng(3)
    t = np.arange(samples) / 10_000.0
    alpha = TWO_PI * f_hz * t
    position = 3e-7 * alpha + 20e-9 * np.sin(alpha + 0.3) + rng.normal(0.0, 1e-9, samples)
    counts = np.rint(position / (0.5e-6 / 4096)).astype(np.int64)
    cycles = int((alpha[-1] - alpha[0]) // TWO_PI)
    return TrialData(t, alpha, counts, start_alpha=0.0, cycles=cycles, samples_lost=0)


@pytest.mark.timeout(60)
@pytest.mark.parametrize("fraction", [0.5, 0.25])
async def test_an_operation_window_steps_the_fraction_of_a_campaign_trial(
    tmp_path: Path, fraction: float
) -> None:
    config = ActuatorConfig.model_validate({
        "name": "x", "bus": {"interface": "virtual", "channel": "gain"},
        "operation": {"learning_gain_fraction": fraction},
    })
    ledger = Ledger(tmp_path / "l.db")
    learning = LearningLink(config.learning)
    initial = learning.state
    books = TrialBooks(config, ledger, Recorder(), learning, LearningWorker(WorkerKind.THREAD))
    data = _trial()
    try:
        campaign = ledger.start_campaign("x", 1, "{}")
        plan = TrialPlan(0, data.cycles, FAlphaProfile.constant(10.0, 5.0))
        closed = await books.close_trial(campaign, plan, data, DivergenceGuard(), 0.0)
        assert closed.verdict.kind is TrialVerdict.LEARNED, closed.verdict.reason
        after_trial = learning.state
        learning.adopt(initial, None)
        window = await books.close_window(data, None, 0, 0.0)
        assert window.verdict.kind is TrialVerdict.LEARNED, window.verdict.reason
        after_window = learning.state
    finally:
        ledger.close()
    knot = np.argmin([abs(abs(k.frequency_hz) - 10.0) for k in after_trial.knots])
    start = initial.knots[0].theta_u if initial.knots else 0.0
    trial_step = after_trial.knots[knot].theta_u - start
    window_step = after_window.knots[knot].theta_u - start
    assert np.linalg.norm(trial_step) > 0.0
    # the update is linear in gamma (Q = I, no ridge at 5·10^4 samples)
    np.testing.assert_allclose(window_step, fraction * trial_step, rtol=1e-6,
                               atol=1e-9 * np.abs(trial_step).max())
