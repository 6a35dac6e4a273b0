"""Issue 11's "done when", offline on the simulator (whole trials through sim_bus.plant, the
board's blend rule, no bus): the paper's 20-trial campaign at 1, 10, 21, 17 Hz, then
RMS(e) <= 3× and RMS(e_td) <= 1.2× their floors at 1, 10, 21, 17 Hz and at the never
visited 5 and 14 Hz, RMS(e) <= 3× during a 1 → 21 Hz ramp, and no update ever raising the
next trial's RMS(e_td) above 1.5× the best so far at a comparable frequency, short trials
included. The benchmark ``benchmarks/bench_rate_aware.py`` prints the same table."""

from __future__ import annotations

import math

import numpy as np
import pytest

from piezo_ilc.service.experiments import rate
from piezo_ilc.service.experiments.analysis import rms
from piezo_ilc.service.experiments.methods import RateAwareILC
from piezo_ilc.service.experiments.runner import NoiseFloors, evaluate, trial_seed
from piezo_ilc.service.experiments.simulator import PlantSimulator
from piezo_ilc.service.experiments.trial import TrialData
from piezo_ilc.service.learning import (
    IncompleteCycleCoverage,
    LearningConfig,
    RateAwareConfig,
    TooFewSamples,
    minimum_trial_cycles,
    tracking_error,
    trend_deviation,
)

ACCEPTED_HZ = (1.0, 10.0, 21.0, 17.0, 5.0, 14.0)
COMPARABLE = 0.2  # the daemon's divergence guard: |f1 − f2| <= 0.2·max(f1, f2)


@pytest.fixture(scope="module")
def study() -> rate.RateStudy:
    return rate.study("default", seed=0)


def by_frequency(study: rate.RateStudy, method: str) -> dict[float, object]:
    return dict(zip(rate.EVALUATION_FREQUENCIES_HZ, study.evaluation[method], strict=True))


@pytest.mark.timeout(600)
def test_rate_aware_model_is_at_the_floor_at_learned_and_unvisited_frequencies(
    study: rate.RateStudy,
) -> None:
    figures = by_frequency(study, rate.RATE_AWARE)
    table = rate.summary_table(study, rate.EVALUATION_FREQUENCIES_HZ)
    print(table)
    assert set(study.learned_hz) == {1.0, 10.0, 17.0, 21.0}
    for f in ACCEPTED_HZ:
        row = figures[f]
        assert row.error_floor_ratio <= 3.0, (f, table)  # type: ignore[attr-defined]
        assert row.floor_ratio <= 1.2, (f, table)  # type: ignore[attr-defined]
    ramp = study.ramp[rate.RATE_AWARE]
    assert ramp.error_floor_ratio <= 3.0, table
    # the knots are the campaign's frequencies, exactly
    knots = [k.frequency_hz for k in study.method_objects[1].state.knots]
    assert knots == [1.0, 10.0, 17.0, 21.0]


@pytest.mark.timeout(600)
def test_one_table_shows_the_problem_the_model_solves(study: rate.RateStudy) -> None:
    one = by_frequency(study, rate.ONE_TABLE)
    # right only at the frequency learned last (17 Hz); the slope is wrong elsewhere
    assert one[17.0].error_floor_ratio <= 3.0  # type: ignore[attr-defined]
    for f in (1.0, 5.0, 10.0, 14.0, 21.0):
        assert one[f].error_floor_ratio > 10.0, f  # type: ignore[attr-defined]
    assert one[1.0].floor_ratio > 1.2  # type: ignore[attr-defined]  # f-dependent α-periodic part
    assert study.ramp[rate.ONE_TABLE].error_floor_ratio > 10.0


def _decimated(data: TrialData, keep_every: int, seed: int) -> TrialData:
    """Classic CAN telemetry: one sample of each block of ``keep_every``, dithered."""
    rng = np.random.default_rng(seed)
    blocks = data.sample_count // keep_every
    keep = np.arange(blocks) * keep_every + rng.integers(0, keep_every, blocks)
    return TrialData(data.t[keep], data.alpha[keep], data.position[keep], data.f_alpha_mean)


@pytest.mark.timeout(900)
def test_no_update_makes_the_next_trial_worse_than_noise_explains() -> None:
    """A campaign of long (10 kHz) and short (1 kHz, dithered, down to the minimum whole
    cycles) trials: after every update, a fresh trial at that frequency has RMS(e_td)
    within 1.5× the best so far at a comparable frequency. The issue's trial (21 Hz,
    5 cycles, 238 samples) is refused, not learned."""
    simulator = PlantSimulator("default")
    design = simulator.design
    method = RateAwareILC("rate-aware", RateAwareConfig(LearningConfig(
        design=design, learning_gain=1.0 / design.shear_gain)))
    floors = NoiseFloors(simulator)
    plan: list[tuple[float, float, int]] = [  # (f_α, cycles, decimation)
        (1.0, 1.5, 1), (1.0, 1.5, 1), (10.0, 15, 1), (10.0, 2, 10), (10.0, 15, 1),
        (21.0, 31, 1), (21.0, 5, 10), (21.0, 17, 10), (21.0, 20, 10), (21.0, 31, 1),
        (17.0, 25, 1), (17.0, 14, 10), (17.0, 20, 10), (1.0, 1, 10), (1.0, 2, 10),
        (10.0, 3, 10), (14.0, 21, 1), (14.0, 15, 10), (21.0, 17, 10), (5.0, 8, 1),
        (5.0, 5, 10),
    ]
    best: list[tuple[float, float]] = []  # (f_α, RMS(e_td)) of every trial so far
    refused = 0
    for j, (f, cycles, decimation) in enumerate(plan):
        data = simulator.run(method.command(0), f, cycles / f, trial_seed(7, j))
        error = tracking_error(data.alpha, data.position, simulator.step_size)
        best.append((f, rms(trend_deviation(data.alpha, error))))
        if decimation > 1:
            data = _decimated(data, decimation, j)
        try:
            method.learn(data)
        except (TooFewSamples, IncompleteCycleCoverage):
            refused += 1
            rate_hz = simulator.sample_rate_hz / decimation
            too_short = cycles < minimum_trial_cycles(method.learner.config, f, rate_hz)
            assert too_short or cycles <= 1, (f, cycles, data.sample_count)
            continue
        figures, _ = evaluate(method.command(0), simulator, f, 1.5, trial_seed(7, 100 + j),
                              floors)
        comparable = [e for g, e in best if abs(g - f) <= COMPARABLE * max(g, f)]
        limit = 1.5 * min(comparable)
        print(f"update {j}: {f:g} Hz, {cycles} cycles / {decimation}: next RMS(e_td) "
              f"{figures.rms_trend_deviation * 1e9:.3f} nm, best {min(comparable) * 1e9:.3f}")
        assert figures.rms_trend_deviation <= limit, (j, f, cycles, decimation)
        best.append((f, figures.rms_trend_deviation))
    assert refused >= 2  # the 238-sample trial and the 1-cycle one at 1 Hz / 1 kHz
    assert math.isfinite(best[-1][1])
