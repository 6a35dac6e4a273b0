"""Issue 3 acceptance: the plant against the project's nominal waveforms.

The tables come from ``service.learning.nominal_tables`` (issue 2), so these tests also
prove that the waveform design and the mechanics agree on the shared conventions.
"""

from __future__ import annotations

import math

import numpy as np
import pytest

from piezo_ilc.service.learning import WaveformDesign, nominal_tables
from piezo_ilc.sim_bus.plant import (
    FIG7_FREQUENCIES_HZ,
    ActuatorParams,
    alpha_reproducibility,
    harmonic_energy_fraction,
    load_actuator,
    noise_floor,
    run_trial,
    trend_deviation,
)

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


def error_slope(record_alpha: np.ndarray, error: np.ndarray) -> float:
    return float(np.polyfit(record_alpha, error, 1)[0])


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
    e_td = trend_deviation(record.alpha, record.error())
    assert harmonic_energy_fraction(record.alpha, e_td, harmonics=5) > 0.8
    # period 2π: the second cycle repeats the first
    cycle = int(record.sample_rate_hz / f_alpha)
    first, second = e_td[:cycle], e_td[cycle : 2 * cycle]
    assert np.corrcoef(first, second)[0, 1] > 0.95


@pytest.mark.parametrize("name", ACTUATORS)
def test_error_slope_changes_with_f_alpha_only_with_rate_effects(
    name: str, nominal: np.ndarray
) -> None:
    params = load_actuator(name)
    kappa = params.step_size_m_per_rad

    def slopes(p: object) -> list[float]:
        out = []
        for f_alpha in (1.0, 21.0):
            record = run_trial(p, nominal, f_alpha, 3.0 / f_alpha)  # type: ignore[arg-type]
            out.append(error_slope(record.alpha, record.error()) / kappa)
        return out

    low, high = slopes(params)
    assert high - low > 0.005  # > 0.5 % of κ: faster stepping, smaller steps
    low_off, high_off = slopes(params.without_rate_effects())
    assert abs(high_off - low_off) < 0.0005


@pytest.mark.parametrize("name", ACTUATORS)
def test_without_disturbances_the_mover_follows_kappa_alpha(
    name: str, nominal: np.ndarray
) -> None:
    params = load_actuator(name).ideal()
    kappa = params.step_size_m_per_rad

    def profile(t: np.ndarray) -> np.ndarray:
        return 1.0 + 20.0 * t  # a ramp through the whole 1–21 Hz range

    for f_alpha in (1.0, 2.0 * math.sqrt(6.0), 21.0, -5.0, profile):  # -5: walking back
        record = run_trial(params, nominal, f_alpha, 1.0)
        desired = kappa * (record.alpha - record.alpha[0])
        true = record.position_true - record.position_true[0]
        measured = record.position_measured - record.position_measured[0]
        assert np.max(np.abs(true - desired)) < 1e-15
        assert np.max(np.abs(measured - desired)) <= params.metres_per_count * (1 + 1e-9)


@pytest.mark.parametrize("name", ACTUATORS)
def test_noise_floor_is_encoder_noise_and_far_below_e_td(name: str, nominal: np.ndarray) -> None:
    params = load_actuator(name)
    floor = noise_floor(params, 10.0, 1.0, seed=3)
    same_with_nominal = noise_floor(params, 10.0, 1.0, seed=3, tables_volts=nominal)
    assert params.encoder_noise_m * 0.8 < floor < params.encoder_noise_m * 1.6
    assert math.isclose(floor, same_with_nominal, rel_tol=0.1)
    record = run_trial(params, nominal, 10.0, 1.0, seed=3)
    e_td = trend_deviation(record.alpha, record.error())
    assert float(np.sqrt(np.mean(e_td**2))) > 5.0 * floor
