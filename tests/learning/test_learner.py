"""The Learner: the convergence theorem on a pure-gain plant, limiting, state, config."""

from __future__ import annotations

import itertools
import json
from concurrent.futures import ThreadPoolExecutor

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from piezo_ilc.service.learning import (
    ConfigurationError,
    IncompleteCycleCoverage,
    Learner,
    LearningConfig,
    LearningState,
    MalformedTrial,
    NonFiniteData,
    StateMismatch,
    WaveformDesign,
    trend_deviation,
    trial_metrics,
)
from tests.learning.helpers import pure_gain_positions, step_profile_alpha

C_HAT = 3e-9
TWO_PI = 2 * np.pi


def _alpha(seed: int, n: int = 6000) -> np.ndarray:
    rng = np.random.default_rng(seed)
    f_alpha = rng.uniform(1.0, 21.0, 6).repeat(n // 6)
    return rng.uniform(-20.0, 20.0) + TWO_PI * np.cumsum(f_alpha) / 10_000.0


def _disturbance(seed: int, harmonics: int):  # type: ignore[no-untyped-def]
    rng = np.random.default_rng(seed + 1)
    amplitudes = rng.standard_normal((2, harmonics)) * 1e-8 / np.arange(1, harmonics + 1)
    slope = rng.uniform(-3e-9, 3e-9)

    def d(alpha: np.ndarray) -> np.ndarray:
        i = np.arange(1, harmonics + 1)
        return (
            np.cos(np.multiply.outer(alpha, i)) @ amplitudes[0]
            + np.sin(np.multiply.outer(alpha, i)) @ amplitudes[1]
            + slope * alpha
        )

    return d


@settings(max_examples=25, deadline=None)
@given(
    gain_ratio=st.floats(0.05, 1.95), plant_ratio=st.floats(0.7, 1.0), seed=st.integers(0, 10**6)
)
def test_error_decreases_monotonically_for_gain_in_the_bound(
    gain_ratio: float, plant_ratio: float, seed: int
) -> None:
    # the true c may differ from ĉ; convergence needs 0 < γc < 2 (γĉ·c/ĉ stays below 2 here)
    config = LearningConfig(learning_gain=gain_ratio / C_HAT, harmonics=12)
    learner = Learner(config)
    alpha = _alpha(seed)
    d = _disturbance(seed, 12)
    c = plant_ratio * C_HAT
    state = learner.initial_state()
    norms = []
    for _ in range(6):
        y = pure_gain_positions(learner, state, alpha, c, d)
        outcome = learner.learn(state, alpha, y)
        assert not outcome.limited
        norms.append(outcome.metrics.rms_error)
        state = outcome.state
    assert state.iteration == 6
    floor = 1e-12 * norms[0]
    for before, after in itertools.pairwise(norms):
        assert after < before or after < floor, norms


@settings(max_examples=15, deadline=None)
@given(seed=st.integers(0, 10**6))
def test_gain_one_over_c_reaches_the_noise_floor_in_one_update(seed: int) -> None:
    learner = Learner(LearningConfig(learning_gain=1.0 / C_HAT, harmonics=12))
    alpha = _alpha(seed)
    d = _disturbance(seed, 12)
    noise = 2e-11
    rng = np.random.default_rng(seed + 2)
    state = learner.initial_state()
    y0 = pure_gain_positions(learner, state, alpha, C_HAT, d) + noise * rng.standard_normal(
        alpha.size
    )
    first = learner.learn(state, alpha, y0)
    y1 = pure_gain_positions(learner, first.state, alpha, C_HAT, d)
    noise1 = noise * rng.standard_normal(alpha.size)
    second = learner.learn(first.state, alpha, y1 + noise1)
    assert first.metrics.rms_error > 50 * noise
    # after one update only the noise (and its tiny fitted part) is left; e is referenced
    # to the first sample (e = κ(α − α₀) − (y − y₀)), whose noise offsets all of it
    assert second.metrics.rms_error < 3 * noise + abs(noise1[0])


def test_nominal_tables_of_the_initial_state_and_learned_tables_differ() -> None:
    learner = Learner(LearningConfig(harmonics=10))
    state = learner.initial_state()
    np.testing.assert_array_equal(learner.tables(state).volts, learner.nominal.volts)
    alpha = _alpha(3)
    outcome = learner.learn(
        state, alpha, pure_gain_positions(learner, state, alpha, C_HAT, _disturbance(3, 5))
    )
    assert outcome.state.iteration == 1 and state.iteration == 0
    np.testing.assert_array_equal(outcome.tables.volts[:2], learner.nominal.volts[:2])  # clamps
    assert np.max(np.abs(outcome.tables.volts[2:] - learner.nominal.volts[2:])) > 0.1
    np.testing.assert_array_equal(learner.tables(outcome.state).volts, outcome.tables.volts)


def test_correction_beyond_the_range_is_limited_and_reported() -> None:
    learner = Learner(LearningConfig(learning_gain=1.0 / C_HAT, harmonics=4))
    alpha = _alpha(4)
    # a 600 nm disturbance needs ≈ 200 V of correction on top of ±189 V shears
    y = 3e-7 * alpha + 6e-7 * np.sin(alpha)
    outcome = learner.learn(learner.initial_state(), alpha, y)
    assert outcome.limited
    assert {limit.channel for limit in outcome.limited} <= {"s1", "s2"}
    assert all(0.0 <= limit.scale < 1.0 for limit in outcome.limited)
    assert max(limit.requested_max_v for limit in outcome.limited) > 250.0
    assert np.max(np.abs(outcome.tables.volts)) <= 250.0
    assert np.max(np.abs(outcome.tables.quantised().volts)) <= 250.0
    # the stored state is the limited one, so its tables are the ones emitted
    np.testing.assert_array_equal(learner.tables(outcome.state).volts, outcome.tables.volts)


def test_refusals_leave_no_update() -> None:
    learner = Learner(LearningConfig(harmonics=5))
    state = learner.initial_state()
    alpha = np.linspace(0.0, 0.5 * TWO_PI, 1000)
    with pytest.raises(IncompleteCycleCoverage):
        learner.learn(state, alpha, 3e-7 * alpha)
    alpha = np.linspace(0.0, 3 * TWO_PI, 1000)
    y = 3e-7 * alpha
    y[10] = np.nan
    with pytest.raises(NonFiniteData):
        learner.learn(state, alpha, y)
    with pytest.raises(MalformedTrial):
        learner.learn(state, alpha, y[:-1])
    assert state.iteration == 0 and not np.any(state.theta_u)


def test_state_json_round_trip_and_refusals() -> None:
    config = LearningConfig(harmonics=6)
    learner = Learner(config)
    alpha = _alpha(5)
    state = learner.learn(
        learner.initial_state(),
        alpha,
        pure_gain_positions(learner, learner.initial_state(), alpha, C_HAT, _disturbance(5, 4)),
    ).state
    again = LearningState.from_json(state.to_json(), config)
    assert again == state
    np.testing.assert_array_equal(again.theta_u, state.theta_u)  # bit-exact floats
    with pytest.raises(StateMismatch, match="does not match"):
        LearningState.from_json(state.to_json(), LearningConfig(harmonics=7))
    with pytest.raises(StateMismatch, match="not valid JSON"):
        LearningState.from_json("{nope")
    data = json.loads(state.to_json())
    data["theta_u"] = data["theta_u"][:-1]
    with pytest.raises(StateMismatch, match="values but basis"):
        LearningState.from_json(json.dumps(data))
    data = json.loads(state.to_json())
    data["theta_u"][0] = "x"
    with pytest.raises(StateMismatch, match="finite numbers"):
        LearningState.from_json(json.dumps(data))
    data = json.loads(state.to_json())
    data["iteration"] = -1
    with pytest.raises(StateMismatch, match="iteration"):
        LearningState.from_json(json.dumps(data))
    with pytest.raises(StateMismatch, match="does not match"):
        Learner(LearningConfig(harmonics=7)).learn(state, alpha, 3e-7 * alpha)


def test_config_validation() -> None:
    with pytest.raises(ConfigurationError, match="0 < γ·ĉ < 2"):
        LearningConfig(learning_gain=2.1 / C_HAT)
    with pytest.raises(ConfigurationError, match="0 < γ·ĉ < 2"):
        LearningConfig(learning_gain=-1.0)
    with pytest.raises(ConfigurationError, match="forgetting"):
        LearningConfig(forgetting=0.0)
    with pytest.raises(ConfigurationError, match="table of at least"):
        LearningConfig(table_length=256, harmonics=100)
    with pytest.raises(ConfigurationError, match="no applied basis"):
        LearningConfig(harmonics=0, slope=False)
    with pytest.raises(ConfigurationError, match="power of two"):
        LearningConfig(table_length=1000)
    config = LearningConfig(design=WaveformDesign(shear_gain=6e-9), learning_gain=1e8)
    assert config.gain_ratio == pytest.approx(0.6)
    names = [f.description for f in LearningConfig(harmonics=3, rbf_count=4).basis_families()]
    assert names == ["fourier(3)", f"rbf(4,{TWO_PI / 8!r})", "slope", "constant"]


def test_forgetting_shrinks_the_learned_parameters() -> None:
    alpha = _alpha(6)
    results = []
    for q in (1.0, 0.5):
        learner = Learner(LearningConfig(harmonics=4, forgetting=q))
        state = learner.initial_state()
        for _ in range(3):
            y = 3e-7 * alpha + 1e-8 * np.sin(alpha)  # the plant ignores the tables here
            state = learner.learn(state, alpha, y).state
        results.append(np.linalg.norm(state.theta_u))
    assert results[1] < 0.7 * results[0]


def test_metrics_and_trend_deviation() -> None:
    alpha = np.linspace(1.0, 1.0 + 4 * TWO_PI, 4001)
    error = 2e-9 + 5e-10 * alpha + 1e-8 * np.sin(alpha)
    metrics = trial_metrics(alpha, error)
    etd = trend_deviation(alpha, error)
    # e_td has no straight-line component left
    line = np.polyfit(alpha, etd, 1)
    np.testing.assert_allclose(line, [0.0, 0.0], atol=1e-18)
    assert metrics.rms_trend_deviation == pytest.approx(np.sqrt(np.mean(etd**2)), rel=1e-12)
    # RMS(e) and max |e| are of the error with its offset removed (tracking_error)
    centred = error - error.mean()
    assert metrics.rms_error == pytest.approx(np.sqrt(np.mean(centred**2)), rel=1e-12)
    assert metrics.max_abs_error == pytest.approx(np.max(np.abs(centred)), rel=1e-12)
    shifted = trial_metrics(alpha, error + 3e-7)  # the reference point does not matter
    assert shifted.rms_error == pytest.approx(metrics.rms_error, rel=1e-9)
    assert metrics.sample_count == 4001
    assert metrics.alpha_coverage == pytest.approx(4 * TWO_PI)
    assert metrics.slope == pytest.approx(
        5e-10 + np.polyfit(alpha, 1e-8 * np.sin(alpha), 1)[0], rel=1e-6
    )
    with pytest.raises(NonFiniteData):
        trial_metrics(alpha, np.full_like(alpha, np.inf))


def test_learn_from_worker_threads_is_deterministic() -> None:
    learner = Learner(LearningConfig(harmonics=20))
    _, alpha = step_profile_alpha((1.0, 10.0, 21.0, 17.0), 0.25)
    state = learner.initial_state()
    y = pure_gain_positions(learner, state, alpha, C_HAT, _disturbance(7, 8))
    with ThreadPoolExecutor(max_workers=2) as pool:
        outcomes = list(pool.map(lambda _: learner.learn(state, alpha, y), range(4)))
    for outcome in outcomes[1:]:
        np.testing.assert_array_equal(outcome.state.theta_u, outcomes[0].state.theta_u)


def test_constant_is_estimated_but_never_applied_nor_integrated() -> None:
    learner = Learner(LearningConfig(harmonics=3))
    alpha = _alpha(8)
    state = learner.initial_state()
    index = learner.parameter_names.index("constant")
    estimates = []
    for _ in range(3):
        y = 3e-7 * alpha + 1e-8 * np.sin(alpha)  # offset in e: −1e-8·(sin α − sin α₀)
        outcome = learner.learn(state, alpha, y)
        estimates.append(outcome.state.theta_u[index])
        state = outcome.state
    assert estimates[0] != 0.0
    np.testing.assert_allclose(estimates, estimates[0], rtol=1e-9)  # not summed up
    only_constant = np.zeros(learner.size)
    only_constant[index] = 1e3
    probe = LearningState(1, only_constant, learner.basis)
    np.testing.assert_array_equal(learner.tables(probe).volts, learner.nominal.volts)
