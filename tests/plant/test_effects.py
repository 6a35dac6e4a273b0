"""Single physical effects, each checked against its own closed-form expectation."""

from __future__ import annotations

import math

import numpy as np

from piezo_ilc.sim_bus.plant import StepperPlant, load_actuator

RATE = 10_000.0


def held_clamp_volts(n: int, shear1: np.ndarray) -> np.ndarray:
    """Group 1 clamped, group 2 lifted, shear 1 driven: the mover follows tip 1."""
    volts = np.zeros((4, n))
    volts[0] = 200.0
    volts[1] = -200.0
    volts[2] = shear1
    return volts


def test_amplifier_lag_is_first_order_with_the_shear_time_constant() -> None:
    params = load_actuator("default").ideal().replace(amplifier_lag=True)
    tau = params.shear_time_constant_s
    n = 40
    shear = np.full(n, 100.0)
    shear[0] = 0.0  # settled at 0 V, then a 100 V step at sample 1
    position = StepperPlant(params).step(held_clamp_volts(n, shear)).position_true
    # The clamp is settled at +200 V from the first sample (the filter starts settled).
    k = np.arange(n - 1)
    expected = params.shear_gain_group1_m_per_v * 100.0 * (1 - np.exp(-(k + 1) / (RATE * tau)))
    np.testing.assert_allclose(position[1:] - position[0], expected, rtol=1e-9, atol=1e-18)


def test_standing_actuator_creeps_after_fast_motion() -> None:
    params = load_actuator("default").ideal().replace(creep=True)
    n_move, n_hold = 200, 20_000
    shear = np.concatenate((np.linspace(0.0, 150.0, n_move), np.full(n_hold, 150.0)))
    position = StepperPlant(params).step(held_clamp_volts(shear.size, shear)).position_true
    held = position[n_move:]
    assert np.all(np.diff(held) >= -1e-18)  # creeps forward, never back, at constant voltage
    # After many creep time constants the gain is the at-rest value 1 + γ·log10(11).
    rest_gain = 1.0 + params.creep_per_decade * math.log10(11.0)
    final = params.shear_gain_group1_m_per_v * 150.0 * rest_gain
    assert math.isclose(held[-1], final, rel_tol=1e-6)
    assert held[-1] - held[0] > 0.5e-9  # nanometres of creep, visible to the encoder


def test_vibration_appears_in_the_measurement_only() -> None:
    params = load_actuator("stiff-hysteretic").ideal().replace(vibration_amplitude_m=2e-9)
    n = 20_000
    volts = held_clamp_volts(n, np.zeros(n))
    chunk = StepperPlant(params).step(volts)
    assert np.all(chunk.position_true == chunk.position_true[0])
    t = np.arange(n) / RATE
    measured = chunk.encoder_counts * params.metres_per_count
    phase = 2 * math.pi * params.vibration_frequency_hz * t
    basis = np.column_stack((np.sin(phase), np.cos(phase), np.ones(n)))
    coefficients = np.linalg.lstsq(basis, measured, rcond=None)[0]
    assert math.isclose(math.hypot(coefficients[0], coefficients[1]), 2e-9, rel_tol=0.02)
