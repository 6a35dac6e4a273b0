"""What the simulated disturbances amount to, measured with the learning core's definitions
of the tracking error and the trendline deviation (``service.experiments.analysis``)."""

from __future__ import annotations

import math

import numpy as np
import pytest

from piezo_ilc.service.experiments.analysis import (
    FIG7_FREQUENCIES_HZ,
    alpha_reproducibility,
    harmonic_energy_fraction,
    noise_floor,
    noise_floors,
    record_error,
    rms,
)
from piezo_ilc.service.learning import (
    Learner,
    LearningConfig,
    WaveformDesign,
    nominal_tables,
    trend_deviation,
)
from piezo_ilc.sim_bus.plant import ActuatorParams, load_actuator, run_trial

ACTUATORS = ["default", "stiff-hysteretic"]


def actuator(name: str) -> ActuatorParams:
    """A shipped actuator; "<name>+bouc-wen" swaps in the Bouc–Wen hysteresis model."""
    base, _, model = name.partition("+")
    params = load_actuator(base)
    return params.replace(hysteresis_model=model) if model else params


@pytest.fixture(scope="module")
def nominal() -> np.ndarray:
    volts: np.ndarray = nominal_tables(WaveformDesign(), 1024).volts
    return volts


@pytest.mark.parametrize("name", [*ACTUATORS, "default+bouc-wen", "stiff-hysteretic+bouc-wen"])
def test_e_td_lines_up_in_alpha_and_not_in_time(name: str, nominal: np.ndarray) -> None:
    result = alpha_reproducibility(actuator(name), nominal)
    assert result.frequencies_hz == FIG7_FREQUENCIES_HZ
    assert result.min_correlation_alpha > 0.9
    assert result.max_abs_correlation_time < 0.5
    # and the curves being compared are tens of nanometres, not noise
    assert float(np.sqrt(np.mean(result.e_td_alpha**2))) > 5e-9


@pytest.mark.parametrize("name", ACTUATORS)
@pytest.mark.parametrize("f_alpha", [1.0, 10.0, 21.0])
def test_e_td_is_mostly_the_first_harmonics_in_alpha(
    name: str, f_alpha: float, nominal: np.ndarray
) -> None:
    record = run_trial(load_actuator(name), nominal, f_alpha, 3.0 / f_alpha)
    e_td = trend_deviation(record.alpha, record_error(record))
    assert harmonic_energy_fraction(record.alpha, e_td, harmonics=5) > 0.8
    # period 2π: the second cycle repeats the first
    cycle = int(record.sample_rate_hz / f_alpha)
    first, second = e_td[:cycle], e_td[cycle : 2 * cycle]
    assert np.corrcoef(first, second)[0, 1] > 0.95


def fitted_slope(params: ActuatorParams, tables: np.ndarray, f_alpha: float) -> float:
    """The error's slope in units of κ, from the Fourier + slope fit of a 3 s trial (a
    straight line through a few cycles would also pick up the periodic part)."""
    learner = Learner(LearningConfig())
    record = run_trial(params, tables, f_alpha, 3.0)
    theta = learner.reconstruct(record.alpha, learner.error_of(record.alpha,
                                                                record.position_measured))
    slope_index = learner.parameter_names.index("slope")
    return float(theta[slope_index]) / params.step_size_m_per_rad


@pytest.mark.parametrize("name", ACTUATORS)
def test_the_step_shrinks_a_few_percent_of_kappa_from_1_to_21_hz(
    name: str, nominal: np.ndarray
) -> None:
    params = load_actuator(name).replace(encoder_noise_m=0.0, vibration_amplitude_m=0.0)
    change = fitted_slope(params, nominal, 21.0) - fitted_slope(params, nominal, 1.0)
    assert change > 0.025  # > 2.5 % of κ (the issue measured 2.6 %): the error grows
    steady = params.without_rate_effects()
    assert abs(fitted_slope(steady, nominal, 21.0) - fitted_slope(steady, nominal, 1.0)) < 5e-4


@pytest.mark.parametrize("name", ACTUATORS)
def test_one_table_learned_at_10_hz_leaves_an_alpha_periodic_error_at_1_hz(name: str) -> None:
    # the rate effects' α-periodic part depends on f_α: what is exact at 10 Hz is not at 1 Hz
    params = load_actuator(name).replace(encoder_noise_m=0.0, vibration_amplitude_m=0.0)
    learner = Learner(LearningConfig(learning_gain=1.0 / params.nominal_shear_gain_m_per_v))
    state = learner.initial_state()
    for seed in range(4):
        record = run_trial(params, learner.tables(state).volts, 10.0, 1.5, seed=seed)
        state = learner.learn(state, record.alpha, record.position_measured).state
    tables = learner.tables(state).volts

    def e_td(f_alpha: float) -> float:
        record = run_trial(params, tables, f_alpha, 2.0, seed=9)
        return rms(trend_deviation(record.alpha, record_error(record)))

    assert e_td(10.0) < 0.15e-9  # learned: (noise-free) nothing left at 10 Hz
    assert e_td(1.0) > 0.4e-9  # the f-dependent α-periodic part


@pytest.mark.parametrize("name", ACTUATORS)
def test_noise_floor_is_the_measurement_and_far_below_e_td(
    name: str, nominal: np.ndarray
) -> None:
    params = load_actuator(name)
    floor = noise_floor(params, 10.0, 1.0, seed=3)
    same_with_nominal = noise_floor(params, 10.0, 1.0, seed=3, tables_volts=nominal)
    measurement = math.hypot(params.encoder_noise_m, params.vibration_amplitude_m / math.sqrt(2))
    assert 0.9 * measurement < floor < 1.1 * measurement
    assert math.isclose(floor, same_with_nominal, rel_tol=0.1)
    both = noise_floors(params, 10.0, 1.0, seed=3)
    assert math.isclose(both.error, both.trend_deviation, rel_tol=0.01)  # e's floor: σ too
    record = run_trial(params, nominal, 10.0, 1.0, seed=3)
    assert rms(trend_deviation(record.alpha, record_error(record))) > 5.0 * floor
