"""The rate-aware learner: the board's blend contract, knots, convergence, safe updates."""

from __future__ import annotations

import itertools
import math

import numpy as np
import pytest

from piezo_ilc.drivers.protocol.tables import blend_weight, sample_tables
from piezo_ilc.service.learning import (
    IncompleteCycleCoverage,
    Knot,
    Learner,
    LearningConfig,
    RateAwareConfig,
    RateAwareLearner,
    RateAwareState,
    SingleTableState,
    StateMismatch,
    TooFewSamples,
    blended_output,
    knot_weights,
    migrate_single_table,
    minimum_trial_cycles,
    tracking_error,
    trend_deviation,
)
from piezo_ilc.service.learning_config import LearningSettings
from tests.learning.rate_plant import RatePlant

C_HAT = 3e-9


def rms(x: np.ndarray) -> float:
    return float(np.sqrt(np.mean(np.square(x))))


def learner_for(gain_ratio: float = 1.0, **learning: object) -> RateAwareLearner:
    config = LearningConfig(learning_gain=gain_ratio / C_HAT, **learning)  # type: ignore[arg-type]
    return RateAwareLearner(RateAwareConfig(config))


def figures(
    plant: RatePlant, learner: RateAwareLearner, state: RateAwareState, f: float, seed: int
) -> tuple[float, float]:
    """RMS(e) and RMS(e_td) [m] of an evaluation trial (nothing learned)."""
    _t, alpha, y = plant.trial(learner, state, f, 1.5, seed)
    e = tracking_error(alpha, y, plant.step_size)
    return rms(e), rms(trend_deviation(alpha, e))


def test_knot_weights_are_the_boards_blend_between_consecutive_knots() -> None:
    knots = np.array([1.0, 4.0, 21.0])
    f = np.array([0.0, 0.5, 1.0, 2.0, 4.0, 9.0, 21.0, 40.0, -2.0])
    weights = knot_weights(knots, f)
    np.testing.assert_allclose(weights.sum(axis=1), 1.0, rtol=0, atol=1e-15)
    assert np.all(np.count_nonzero(weights, axis=1) <= 2)
    np.testing.assert_array_equal(weights[[0, 1, 2], 0], 1.0)  # below: the lowest knot
    np.testing.assert_array_equal(weights[[6, 7], 2], 1.0)  # above: the highest
    np.testing.assert_allclose(weights[3, 1], blend_weight(2.0, 1.0, 4.0), rtol=0, atol=0)
    np.testing.assert_allclose(weights[5, 2], blend_weight(9.0, 4.0, 21.0), rtol=0, atol=0)
    np.testing.assert_array_equal(weights[8], weights[3])  # |f|: the board's rule
    tables = np.random.default_rng(0).normal(size=(3, 4, 64))
    alpha = np.linspace(0.0, 9.0, f.size)
    expected = np.stack(
        [weights[k] @ np.stack([sample_tables(tables[j], alpha[k : k + 1])[:, 0]
                                for j in range(3)]) for k in range(f.size)], axis=1
    )
    np.testing.assert_allclose(blended_output(knots, tables, alpha, f), expected, atol=1e-12)


def test_constant_trials_make_knots_and_leave_the_others_bit_for_bit() -> None:
    plant, learner = RatePlant(), learner_for(harmonics=40)
    state = learner.initial_state()
    for f in (10.0, 21.0):
        state = learner.learn(state, *plant.trial(learner, state, f, 1.0, seed=int(f))).state
    assert [k.frequency_hz for k in state.knots] == [10.0, 21.0]
    outcome = learner.learn(state, *plant.trial(learner, state, 10.3, 1.0, seed=3))
    assert [k.frequency_hz for k in outcome.state.knots] == [10.0, 21.0]  # within 5 %
    before, after = state.knots, outcome.state.knots
    np.testing.assert_array_equal(after[1].theta_u, before[1].theta_u)  # 21 Hz untouched
    assert not np.array_equal(after[0].theta_u, before[0].theta_u)
    assert [(k.frequency_hz, k.updated, k.created) for k in outcome.knots] == [
        (10.0, True, False), (21.0, False, False)
    ]
    assert after[0].updates == 2 and after[1].updates == 1
    assert "not updated" in outcome.knots[1].reason


@pytest.mark.parametrize("gain_ratio", [0.5, 1.0, 1.5])
def test_every_learned_and_interpolated_frequency_converges(gain_ratio: float) -> None:
    """The paper's bound per knot: 0 < γc < 2 (c = 1.05ĉ here) gives a monotone decrease;
    with rate effects linear in ln f the knots' blend is exact in between."""
    plant, learner = RatePlant(), learner_for(gain_ratio, harmonics=40)
    state = learner.initial_state()
    history: dict[float, list[float]] = {}
    for trial in range(36):  # twelve per knot: |1 − γc|^12 < 0.002 for every gain here
        f = (2.0, 16.0, 6.0)[trial % 3]
        t, alpha, y = plant.trial(learner, state, f, 1.0, seed=trial)
        outcome = learner.learn(state, t, alpha, y)
        history.setdefault(f, []).append(outcome.metrics.rms_trend_deviation)
        state = outcome.state
    for runs in history.values():
        floor_ish = 1.3 * plant.noise_m
        assert all(b > a or b < floor_ish for a, b in zip(runs[1:], runs[:-1], strict=True)), runs
        assert runs[-1] < floor_ish, runs
    for f in (3.0, 11.0):  # never visited
        error, deviation = figures(plant, learner, state, f, seed=100)
        assert deviation < 1.15 * plant.noise_m and error < 1.6 * plant.noise_m, (f, error)


def test_one_table_cannot_do_what_the_knots_do() -> None:
    plant = RatePlant()
    single, state = Learner(LearningConfig(learning_gain=1 / C_HAT, harmonics=40)), None
    rate_aware = learner_for(harmonics=40)
    one = migrate_single_table(single.initial_state(), 1.0, rate_aware.config)
    for trial in range(8):
        f = (2.0, 16.0)[trial % 2]
        _t, alpha, y = plant.trial(rate_aware, one, f, 1.0, seed=trial)
        state = single.learn(state or single.initial_state(), alpha, y).state
        one = migrate_single_table(state, 1.0, rate_aware.config)
    error, _ = figures(plant, rate_aware, one, 2.0, seed=100)
    assert error > 10 * plant.noise_m  # the slope is right only at the last frequency


def test_a_ramp_trial_updates_the_knots_along_it() -> None:
    plant, learner = RatePlant(), learner_for(harmonics=40)
    state = learner.initial_state()

    def ramp(t: np.ndarray) -> np.ndarray:
        return 2.0 * np.exp(np.log(8.0) * t / 3.0)  # 2 → 16 Hz in 3 s

    for trial in range(4):
        outcome = learner.learn(state, *plant.trial(learner, state, ramp, 3.0, seed=trial))
        state = outcome.state
    knots = [k.frequency_hz for k in state.knots]
    assert knots[0] == pytest.approx(2.0, rel=0.05) and knots[-1] == pytest.approx(16, rel=0.05)
    assert len(knots) >= 4  # the ends and fill knots at most a factor 2 apart
    assert max(b / a for a, b in itertools.pairwise(knots)) <= 2.0 + 1e-9
    assert len(outcome.frequency_metrics) == len(knots)
    for f in (3.0, 7.0, 12.0):
        _, deviation = figures(plant, learner, state, f, seed=200)
        assert deviation < 1.3 * plant.noise_m, f


def test_too_short_a_trial_is_refused_and_the_minimum_is_enough() -> None:
    plant, learner = RatePlant(), learner_for()
    # the trial: 21 Hz, 1 kHz telemetry (dithered), 5 cycles: 238 samples, 201
    # parameters per knot
    assert minimum_trial_cycles(learner.config, 21.0, 1000.0) == 17
    assert learner.minimum_trial_cycles(-21.0, 1000.0) == 17
    assert minimum_trial_cycles(learner.config, 10.0, 10_000.0) == 1
    state = learner.initial_state()
    short = plant.trial(learner, state, 21.0, 5 / 21.0, seed=1, decimation=10)
    assert short[0].shape[0] == 238
    with pytest.raises(TooFewSamples, match="804 needed"):
        learner.learn(state, *short)
    enough = plant.trial(learner, state, 21.0, 17 / 21.0, seed=2, decimation=10)
    assert learner.learn(state, *enough).knots[0].updated
    with pytest.raises(TooFewSamples):
        learner.learn(state, *plant.trial(learner, state, 21.0, 16 / 21.0, seed=3, decimation=10))


def test_less_than_a_cycle_on_a_new_state_is_refused_as_such() -> None:
    # the last knot candidate dropped used to leave no knot at all, and a ValueError
    plant, learner = RatePlant(), learner_for()
    state = learner.initial_state()
    with pytest.raises(TooFewSamples, match="500 samples, 804 needed"):
        learner.learn(state, *plant.trial(learner, state, 10.0, 0.05, seed=4))
    with pytest.raises(IncompleteCycleCoverage, match="a whole cycle needed"):
        learner.learn(state, *plant.trial(learner, state, 10.0, 0.09, seed=5))


def test_predicted_noise_gain_is_what_an_update_adds() -> None:
    """Learning from pure noise (an exact actuator): the RMS of the update's table
    correction per unit of noise is the predicted noise gain, here held at the limit."""
    learner = learner_for(gain_ratio=1.0, harmonics=100)
    state = learner.initial_state()
    rng = np.random.default_rng(0)
    sigma = 1e-9
    injected, predicted = [], []
    for _ in range(12):
        # 22 cycles at 21 Hz, 1 kHz dithered: 1047 samples for 201 parameters
        blocks = np.arange(1047) * 10 + rng.integers(0, 10, 1047)
        t = blocks / 10_000.0
        alpha = 2 * np.pi * 21.0 * t
        y = 3e-7 * alpha + rng.normal(0.0, sigma, t.shape)
        outcome = learner.learn(state, t, alpha, y)
        correction = learner.knots(outcome.state)[0].tables.volts[2:] - learner.nominal.volts[2:]
        injected.append(rms(C_HAT * correction) / sigma)
        predicted.append(outcome.knots[0].noise_gain)
    assert rms(np.array(injected)) == pytest.approx(rms(np.array(predicted)), rel=0.15)
    assert max(predicted) <= learner.learning.noise_gain_limit + 1e-9
    assert outcome.knots[0].least_squares_noise_gain > 1.2 * learner.learning.noise_gain_limit
    assert "shrunk" in outcome.knots[0].reason and outcome.fit.ridge > 0.0


def test_short_updates_never_make_the_next_trial_much_worse() -> None:
    """After learning from long trials, every accepted short trial (1 kHz, 17…40 cycles)
    keeps the next trial within 1.5× the best RMS(e_td) so far."""
    plant, learner = RatePlant(), learner_for(gain_ratio=1.0)
    state = learner.initial_state()
    best = math.inf
    for trial in range(4):
        outcome = learner.learn(state, *plant.trial(learner, state, 21.0, 1.5, seed=trial))
        state = outcome.state
    for trial, cycles in enumerate((17, 20, 25, 17, 30, 40, 18)):
        t, alpha, y = plant.trial(learner, state, 21.0, cycles / 21.0, 50 + trial, decimation=10)
        outcome = learner.learn(state, t, alpha, y)
        state = outcome.state
        _, deviation = figures(plant, learner, state, 21.0, seed=500 + trial)
        best = min(best, outcome.metrics.rms_trend_deviation, deviation)
        assert deviation <= 1.5 * best, (cycles, deviation, best)


def test_walking_backwards_has_knots_of_its_own() -> None:
    plant, learner = RatePlant(), learner_for(harmonics=40)
    state = learner.learn(learner.initial_state(),
                          *plant.trial(learner, learner.initial_state(), 8.0, 1.0, 1)).state
    mirrored = learner.tables_at(state, -8.0)
    np.testing.assert_array_equal(mirrored.volts, learner.tables_at(state, 8.0).volts)
    outcome = learner.learn(state, *plant.trial(learner, state, -8.0, 1.0, 2))
    assert outcome.direction == -1
    assert [k.frequency_hz for k in outcome.state.knots] == [-8.0, 8.0]
    np.testing.assert_array_equal(outcome.state.knots[1].theta_u, state.knots[0].theta_u)
    assert outcome.knots[0].created  # started from the forward knot it ran (mirrored)
    no_mirror = RateAwareLearner(RateAwareConfig(learner.learning, mirror_direction=False))
    np.testing.assert_array_equal(no_mirror.tables_at(state, -8.0).volts, learner.nominal.volts)


def test_tables_at_follow_the_blend_rule() -> None:
    learner = learner_for(harmonics=4)
    rng = np.random.default_rng(5)
    knots = tuple(Knot(f, rng.normal(0, 2.0, learner.size), 1) for f in (2.0, 8.0))
    state = RateAwareState(2, learner.basis, tuple(learner.forgetting), knots)
    tables = {k.frequency_hz: k.tables.volts for k in learner.knots(state)}
    np.testing.assert_array_equal(learner.tables_at(state, 2.0).volts, tables[2.0])
    np.testing.assert_array_equal(learner.tables_at(state, 1.0).volts, tables[2.0])
    np.testing.assert_array_equal(learner.tables_at(state, 30.0).volts, tables[8.0])
    w = float(blend_weight(4.0, 2.0, 8.0))
    np.testing.assert_allclose(learner.tables_at(state, 4.0).volts,
                               (1 - w) * tables[2.0] + w * tables[8.0], rtol=0, atol=1e-12)
    np.testing.assert_array_equal(learner.tables_at(learner.initial_state(), 5.0).volts,
                                  learner.nominal.volts)


def test_state_json_round_trip_and_refusals() -> None:
    plant, learner = RatePlant(), learner_for(harmonics=6)
    state = learner.learn(learner.initial_state(),
                          *plant.trial(learner, learner.initial_state(), 5.0, 1.0, 0)).state
    text = state.to_json()
    assert RateAwareState.from_json(text, learner.config) == state
    data = __import__("json").loads(text)
    assert (data["format"], data["version"], data["model"]) == (
        "piezo-ilc/learning-state", 3, "rate-aware"
    )
    single = Learner(learner.learning).initial_state().to_json()
    with pytest.raises(SingleTableState, match="single-table learning state"):
        RateAwareState.from_json(single, learner.config)
    with pytest.raises(StateMismatch, match="rate-aware learning state"):
        __import__("piezo_ilc.service.learning", fromlist=["LearningState"]).LearningState \
            .from_json(text)
    with pytest.raises(StateMismatch, match="does not match"):
        RateAwareState.from_json(text, learner_for(harmonics=7).config)
    with pytest.raises(StateMismatch, match="nested too deeply"):
        RateAwareState.from_json("[" * 100_000)
    for broken in (
        text.replace('"model": "rate-aware"', '"model": "other"'),
        text.replace('"updates": 1', '"updates": -1'),
        text.replace('"frequency_hz": 5.0', '"frequency_hz": NaN'),
        text.replace('"iteration": 1', '"iteration": true'),
        text.replace('"knots": [', '"knots": [{"frequency_hz": 5.0, "updates": 0, '
                     '"theta_u": []}, '),
    ):
        with pytest.raises(StateMismatch):
            RateAwareState.from_json(broken, learner.config)
    too_many = RateAwareState(0, state.basis, state.forgetting, tuple(
        Knot(float(f), state.knots[0].theta_u) for f in range(1, 18)
    ))
    with pytest.raises(StateMismatch, match="max_knots"):
        RateAwareState.from_json(too_many.to_json(), learner.config)


def test_learning_refuses_before_any_change_and_is_reproducible_from_json() -> None:
    plant = RatePlant()
    settings = LearningSettings(harmonics=8, gain_ratio=1.0)
    learner = RateAwareLearner(settings.to_rate_aware_config())
    state = learner.initial_state()
    t, alpha, y = plant.trial(learner, state, 4.0, 1.0, seed=1)
    again = RateAwareLearner(
        LearningSettings.model_validate_json(settings.model_dump_json()).to_rate_aware_config()
    )
    first = learner.learn(state, t, alpha, y)
    second = again.learn(RateAwareState.from_json(state.to_json()), t, alpha, y)
    assert first.state == second.state  # what a worker process computes from JSON
    with pytest.raises(TooFewSamples):
        learner.learn(first.state, t[:50], alpha[:50], y[:50])
    assert first.state.iteration == 1 and state.iteration == 0 and not state.knots
