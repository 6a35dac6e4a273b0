"""StepperPlant: chunking, determinism, input handling and physical sanity."""

from __future__ import annotations

import itertools
import math

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from numpy.testing import assert_allclose, assert_array_equal

from piezo_ilc.drivers.protocol.tables import sample_tables
from piezo_ilc.sim_bus.plant import (
    PlantInputError,
    StepperPlant,
    load_actuator,
    reference_tables,
)

RATE = 10_000.0


def walking_volts(params_name: str, f_alpha: float, n: int) -> np.ndarray:
    params = load_actuator(params_name)
    alpha = 2.0 * math.pi * f_alpha * np.arange(n) / RATE
    return sample_tables(reference_tables(params), alpha)


@pytest.mark.parametrize("name", ["default", "stiff-hysteretic"])
def test_chunks_of_any_size_give_the_same_result(name: str) -> None:
    params = load_actuator(name)
    volts = walking_volts(name, 13.0, 12_000)
    whole = StepperPlant(params, seed=5).step(volts)
    plant = StepperPlant(params, seed=5)
    sizes = np.random.default_rng(2).integers(1, 1001, size=200)
    edges = np.concatenate(([0], np.cumsum(sizes)))
    edges = [*edges[edges < volts.shape[1]].tolist(), volts.shape[1]]
    parts = [plant.step(volts[:, a:b]) for a, b in itertools.pairwise(edges)]
    assert_allclose(
        np.concatenate([p.position_true for p in parts]), whole.position_true, rtol=0, atol=1e-15
    )
    assert_array_equal(np.concatenate([p.encoder_counts for p in parts]), whole.encoder_counts)
    assert plant.samples_done == volts.shape[1]


def test_seeded_and_deterministic() -> None:
    params = load_actuator("default")
    volts = walking_volts("default", 7.0, 4000)
    a = StepperPlant(params, seed=1).step(volts)
    b = StepperPlant(params, seed=1).step(volts)
    c = StepperPlant(params, seed=2).step(volts)
    assert_array_equal(a.encoder_counts, b.encoder_counts)
    assert_array_equal(a.position_true, c.position_true)  # the mechanics have no noise
    assert not np.array_equal(a.encoder_counts, c.encoder_counts)  # the encoder noise does
    assert a.encoder_counts.dtype == np.int64 and a.position_true.dtype == np.float64


def test_reset_restarts_from_rest() -> None:
    plant = StepperPlant(load_actuator("stiff-hysteretic"), seed=4)
    volts = walking_volts("stiff-hysteretic", 5.0, 3000)
    first = plant.step(volts)
    plant.reset()
    assert plant.mover_position == 0.0 and plant.samples_done == 0
    assert_array_equal(plant.step(volts).encoder_counts, first.encoder_counts)


@pytest.mark.parametrize(
    "bad",
    [np.zeros((3, 10)), np.zeros(40), np.full((4, 5), np.nan), [["a"] * 3] * 4],
)
def test_bad_voltages_raise_and_leave_the_state_alone(bad: object) -> None:
    params = load_actuator("default")
    volts = walking_volts("default", 9.0, 2000)
    reference = StepperPlant(params, seed=0).step(volts)
    plant = StepperPlant(params, seed=0)
    plant.step(volts[:, :1000])
    with pytest.raises(PlantInputError):
        plant.step(bad)
    assert plant.samples_done == 1000
    assert_array_equal(plant.step(volts[:, 1000:]).encoder_counts, reference.encoder_counts[1000:])


def test_empty_chunk_is_a_no_op() -> None:
    plant = StepperPlant(load_actuator("default"))
    chunk = plant.step(np.zeros((4, 0)))
    assert chunk.position_true.shape == (0,) and plant.samples_done == 0


def test_voltages_beyond_the_rails_saturate_and_are_counted() -> None:
    params = load_actuator("default")
    volts = walking_volts("default", 9.0, 1000)
    over = volts.copy()
    over[2, 100:110] = 400.0
    expected = volts.copy()
    expected[2, 100:110] = params.voltage_max
    plant = StepperPlant(params)
    got = plant.step(over)
    assert plant.saturated_samples == 10
    assert_array_equal(got.position_true, StepperPlant(params).step(expected).position_true)


def test_no_motion_without_a_clamped_group() -> None:
    params = load_actuator("default")
    n = 5000
    t = np.arange(n) / RATE
    volts = np.empty((4, n))
    volts[0:2] = -200.0  # both lifted
    volts[2] = 150.0 * np.sin(2 * np.pi * 7.0 * t)
    volts[3] = -120.0 * np.sin(2 * np.pi * 3.0 * t)
    chunk = StepperPlant(params).step(volts)
    assert np.all(chunk.position_true == 0.0)


def test_mover_never_outruns_the_faster_tip_and_the_softer_contact_slips() -> None:
    # Both groups clamped (constant stiffness), shears ramping at different speeds: the
    # mover moves between the two tips' speeds, and the contacts slip once the spring
    # deflection reaches its Coulomb limit.
    params = load_actuator("default").ideal().replace(shear_gain_group2_m_per_v=2.7e-9)
    n = 4000
    volts = np.zeros((4, n))
    volts[0] = 200.0
    volts[1] = 120.0  # group 2 softer
    volts[2] = np.linspace(-200.0, 200.0, n)
    volts[3] = np.linspace(-200.0, 100.0, n)
    position = StepperPlant(params).step(volts).position_true
    tip1 = params.shear_gain_group1_m_per_v * volts[2]
    tip2 = params.shear_gain_group2_m_per_v * volts[3]
    step, step1, step2 = np.diff(position), np.diff(tip1), np.diff(tip2)
    tolerance = 1e-18
    assert np.all(step <= np.maximum(step1, step2) + tolerance)
    assert np.all(step >= np.minimum(step1, step2) - tolerance)
    # The tips separated by ~0.5 µm, far beyond the slip deflection, and the mover
    # stayed with the stiffer group 1: the softer contact slipped.
    separation = (tip1[-1] - tip1[0]) - (tip2[-1] - tip2[0])
    assert separation > 10 * params.slip_deflection_m
    lag_behind_tip1 = (tip1[-1] - tip1[0]) - (position[-1] - position[0])
    assert 0.0 < lag_behind_tip1 <= 2.0 * params.slip_deflection_m


@pytest.mark.parametrize("name", ["default", "stiff-hysteretic"])
def test_position_is_continuous_through_takeovers(name: str) -> None:
    params = load_actuator(name)
    f_alpha = 21.0
    volts = walking_volts(name, f_alpha, 5000)
    position = StepperPlant(params).step(volts).position_true
    nominal_step = params.step_size_m_per_rad * 2 * math.pi * f_alpha / RATE
    # from rest the rate gain first settles (the standing actuator has crept): skip 10 τ
    settled = round(10 * params.creep_time_constant_s * RATE)
    assert np.max(np.abs(np.diff(position[settled:]))) < 2.0 * nominal_step
    assert position[-1] > 0.4 * params.step_size_m_per_rad * 2 * math.pi * f_alpha * 0.5


def test_encoder_reads_the_true_position_within_noise_and_quantisation() -> None:
    params = load_actuator("default")
    volts = walking_volts("default", 4.0, 8000)
    chunk = StepperPlant(params, seed=9).step(volts)
    measured = chunk.encoder_counts * params.metres_per_count
    deviation = measured - chunk.position_true
    assert abs(np.sqrt(np.mean(deviation**2)) - params.encoder_noise_m) < 0.25e-9
    exact = StepperPlant(params.replace(encoder_noise_m=0.0)).step(volts)
    assert_array_equal(
        exact.encoder_counts, np.floor(exact.position_true / params.metres_per_count)
    )


@settings(max_examples=25, deadline=None)
@given(
    seed=st.integers(0, 2**31 - 1),
    name=st.sampled_from(["default", "stiff-hysteretic"]),
    model=st.sampled_from(["prandtl-ishlinskii", "bouc-wen", "none"]),
    split=st.integers(1, 400),
)
def test_arbitrary_voltages_stay_finite_and_chunk_invariant(
    seed: int, name: str, model: str, split: int
) -> None:
    # Random smooth-ish voltages that cross the contact threshold often: many touch-downs,
    # lift-offs, takeovers and slips, well outside what walking tables produce.
    params = load_actuator(name).replace(hysteresis_model=model)
    rng = np.random.default_rng(seed)
    n = 800
    volts = np.cumsum(rng.normal(0.0, 15.0, size=(4, n)), axis=1)
    volts = np.clip(volts, params.voltage_min, params.voltage_max)
    whole = StepperPlant(params, seed=1).step(volts)
    assert np.all(np.isfinite(whole.position_true))
    plant = StepperPlant(params, seed=1)
    first = plant.step(volts[:, :split])
    second = plant.step(volts[:, split:])
    assert_allclose(
        np.concatenate((first.position_true, second.position_true)),
        whole.position_true, rtol=0, atol=1e-15,
    )
    assert_array_equal(
        np.concatenate((first.encoder_counts, second.encoder_counts)), whole.encoder_counts
    )
