"""run_trial: α integration, periodic table interpolation, record layout, bad input."""

from __future__ import annotations

import math

import numpy as np
import pytest
from numpy.testing import assert_allclose, assert_array_equal

from piezo_ilc.drivers.protocol.tables import sample_tables
from piezo_ilc.sim_bus.plant import (
    PlantInputError,
    StepperPlant,
    load_actuator,
    reference_tables,
    run_trial,
)
from piezo_ilc.sim_bus.plant.trial import warmup_samples


def test_tables_are_sampled_periodically_and_linearly() -> None:
    length = 8
    tables = np.arange(4 * length, dtype=np.float64).reshape(4, length) ** 1.5
    at_entries = 2 * math.pi * np.arange(length) / length
    assert_allclose(sample_tables(tables, at_entries), tables, rtol=0, atol=1e-12)
    assert_allclose(sample_tables(tables, at_entries + 6 * math.pi), tables, rtol=0, atol=1e-9)
    midway = sample_tables(tables, np.array([2 * math.pi * (length - 0.5) / length]))
    assert_allclose(midway[:, 0], 0.5 * (tables[:, -1] + tables[:, 0]), rtol=1e-12)
    assert_allclose(sample_tables(tables, np.array([-2 * math.pi / length]))[:, 0], tables[:, -1])


def test_alpha_integrates_a_callable_profile() -> None:
    params = load_actuator("default")
    record = run_trial(
        params, reference_tables(params), lambda t: 1.0 + 10.0 * t, 0.5, alpha0=0.3
    )
    expected = 0.3 + 2 * math.pi * (record.t + 5.0 * record.t**2)
    assert_allclose(record.alpha, expected, rtol=0, atol=1e-9)
    assert_allclose(record.f_alpha, 1.0 + 10.0 * record.t)


def test_record_layout_and_measured_position() -> None:
    params = load_actuator("default")
    record = run_trial(params, reference_tables(params), 5.0, 0.2, sample_rate_hz=5000.0)
    n = 1000
    assert record.t.shape == record.alpha.shape == record.position_true.shape == (n,)
    assert record.volts.shape == (4, n)
    assert record.sample_rate_hz == 5000.0
    assert_allclose(np.diff(record.t), 1 / 5000.0)
    assert_array_equal(record.position_measured, record.encoder_counts * params.metres_per_count)
    assert np.all(np.diff(record.alpha) > 0)


def test_trial_equals_stepping_the_plant_by_hand() -> None:
    params = load_actuator("stiff-hysteretic")
    tables = reference_tables(params)
    record = run_trial(params, tables, 3.0, 0.3, seed=7, warmup_s=0.0, warmup_cycles=0.0)
    plant = StepperPlant(params, seed=7)
    assert_array_equal(plant.step(record.volts).encoder_counts, record.encoder_counts)


@pytest.mark.parametrize(
    ("tables", "f_alpha", "duration"),
    [
        (np.zeros((3, 16)), 1.0, 1.0),
        (np.full((4, 16), np.nan), 1.0, 1.0),
        (np.zeros((4, 16)), float("nan"), 1.0),
        (np.zeros((4, 16)), lambda t: np.where(t > 0.1, np.inf, 1.0), 1.0),
        (np.zeros((4, 16)), 1.0, -1.0),
        (np.zeros((4, 16)), 1.0, 1e-5),
    ],
)
def test_bad_trial_input_raises(tables: np.ndarray, f_alpha: object, duration: float) -> None:
    with pytest.raises(PlantInputError):
        run_trial(load_actuator("default"), tables, f_alpha, duration)  # type: ignore[arg-type]


def test_warm_up_walks_at_least_one_whole_cycle() -> None:
    assert warmup_samples(1.0, 10_000.0) == 10_000  # 1 s at 1 Hz: one cycle
    assert warmup_samples(-2.0, 10_000.0) == 5_000  # walking back: |f|
    assert warmup_samples(21.0, 10_000.0) == 2_500  # the 0.25 s floor is longer
    assert warmup_samples(0.0, 10_000.0) == 2_500  # standing: the time floor only
    params = load_actuator("default")
    tables = reference_tables(params)
    record = run_trial(params, tables, 1.0, 0.2, seed=3)
    plant = StepperPlant(params, seed=3)
    plant.step(sample_tables(tables, 2 * math.pi * (np.arange(-10_000, 0) / 10_000.0)))
    assert_array_equal(plant.step(record.volts).encoder_counts, record.encoder_counts)
