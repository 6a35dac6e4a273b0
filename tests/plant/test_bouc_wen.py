"""Bouc–Wen closed form: agrees with a fine numerical integration, is rate-independent."""

from __future__ import annotations

import math

import numpy as np
from numpy.testing import assert_allclose, assert_array_equal

from piezo_ilc.drivers.protocol.tables import sample_tables
from piezo_ilc.sim_bus.plant import StepperPlant, load_actuator, reference_tables
from piezo_ilc.sim_bus.plant.bouc_wen import BoucWenShape, bouc_wen

SHAPE = BoucWenShape.from_fraction(0.2, 30.0)


def euler_reference(u: np.ndarray, u_previous: float, z: float) -> np.ndarray:
    """dz = A du − β|du| z − γ du |z|, integrated with 0.01 V steps along the path."""
    out = np.empty_like(u)
    last = u_previous
    for i, target in enumerate(u):
        pieces = max(1, math.ceil(abs(target - last) / 0.01))
        du = (target - last) / pieces
        for _ in range(pieces):
            z += SHAPE.a * du - SHAPE.beta * abs(du) * z - SHAPE.gamma * du * abs(z)
        out[i] = z
        last = target
    return out


def test_closed_form_matches_numerical_integration() -> None:
    u = np.concatenate(
        (np.linspace(0, 120, 25), np.linspace(118, -90, 30), np.linspace(-85, 10, 12), [10.0])
    )
    z, final = bouc_wen(u, 0.0, 0.0, SHAPE)
    # Euler with 0.01 V steps is accurate to a few 1e-4 V; a wrong branch is off by ~0.1 V.
    assert_allclose(z, euler_reference(u, 0.0, 0.0), rtol=0, atol=1e-3)
    assert final == z[-1]


def test_hysteresis_is_rate_independent_and_has_a_loop() -> None:
    coarse = np.concatenate((np.linspace(-100, 100, 21), np.linspace(90, -100, 20)))
    fine = np.interp(np.linspace(0, 40, 401), np.arange(41), coarse)
    z_coarse, _ = bouc_wen(coarse, -100.0, 0.0, SHAPE)
    z_fine, _ = bouc_wen(fine, -100.0, 0.0, SHAPE)
    assert_allclose(z_fine[::10], z_coarse, rtol=0, atol=1e-12)
    # At u = 0 the rising and the falling branch differ: a loop, not a curve.
    assert z_coarse[10] > 0.5 and z_coarse[30] < -0.5


def test_slope_after_a_reversal_matches_the_fraction() -> None:
    u = np.concatenate((np.linspace(0, 200, 401), np.linspace(199.5, 199.0, 2)))
    z, _ = bouc_wen(u, 0.0, 0.0, SHAPE)  # saturated on the way up, then reverses
    strain = u - z
    slope = (strain[-1] - strain[-2]) / (u[-1] - u[-2])
    assert math.isclose(slope, 1.0 - 0.2, abs_tol=0.01)


def test_plant_with_bouc_wen_is_chunk_invariant() -> None:
    params = load_actuator("stiff-hysteretic").replace(hysteresis_model="bouc-wen")
    alpha = 2 * math.pi * 6.0 * np.arange(6000) / params.sample_rate_hz
    volts = sample_tables(reference_tables(params), alpha)
    whole = StepperPlant(params, seed=1).step(volts)
    plant = StepperPlant(params, seed=1)
    parts = [plant.step(volts[:, i : i + 337]) for i in range(0, volts.shape[1], 337)]
    assert_allclose(
        np.concatenate([p.position_true for p in parts]), whole.position_true, rtol=0, atol=1e-15
    )
    assert_array_equal(np.concatenate([p.encoder_counts for p in parts]), whole.encoder_counts)
