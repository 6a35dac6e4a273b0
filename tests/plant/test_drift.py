"""The slow-drift option: shear gain and friction change with the plant's running time."""

from __future__ import annotations

import math

import numpy as np
import pytest

from piezo_ilc.sim_bus.plant import (
    ActuatorConfigError,
    PlantInputError,
    StepperPlant,
    load_actuator,
    reference_tables,
    run_trial,
)

RATE = 10_000.0


def held_tip(params: object, start_time_s: float) -> float:
    """Position after a 100 V step of shear 1 with group 1 clamped."""
    n = 50
    volts = np.zeros((4, n))
    volts[0], volts[1] = 200.0, -200.0
    volts[2, 1:] = 100.0
    chunk = StepperPlant(params, start_time_s=start_time_s).step(volts)  # type: ignore[arg-type]
    return float(chunk.position_true[-1] - chunk.position_true[0])


def test_drift_is_off_by_default_in_every_shipped_actuator() -> None:
    for name in ("default", "stiff-hysteretic"):
        params = load_actuator(name)
        assert not params.drifts
        assert params.shear_gain_drift_per_minute == params.slip_deflection_drift_per_minute == 0


def test_shear_gain_drifts_one_percent_per_minute() -> None:
    params = load_actuator("default").ideal().replace(shear_gain_drift_per_minute=0.01)
    at_start = held_tip(params, 0.0)
    after_a_minute = held_tip(params, 60.0)
    assert math.isclose(after_a_minute / at_start, 1.01, rel_tol=1e-6)
    # the drifting plant gains 1 %/min over the 5 ms of the step too: 1e-6 relative
    assert math.isclose(held_tip(params.without_drift(), 60.0), at_start, rel_tol=1e-5)


def test_drift_continues_across_trials_and_changes_the_walk() -> None:
    base = load_actuator("default")
    params = base.replace(shear_gain_drift_per_minute=0.01, slip_deflection_drift_per_minute=-0.05)
    tables = reference_tables(base)
    first = run_trial(params, tables, 10.0, 0.5, seed=1, start_time_s=0.0)
    later = run_trial(params, tables, 10.0, 0.5, seed=1, start_time_s=120.0)
    steady = run_trial(params.without_drift(), tables, 10.0, 0.5, seed=1, start_time_s=120.0)
    stroke = [float(r.position_true[-1] - r.position_true[0]) for r in (first, later, steady)]
    assert stroke[1] / stroke[0] == pytest.approx(1.02, rel=0.005)  # 2 % more gain after 2 min
    assert stroke[2] / stroke[0] == pytest.approx(1.0, abs=1e-3)


@pytest.mark.parametrize(
    "name", ["shear_gain_drift_per_minute", "slip_deflection_drift_per_minute"]
)
def test_drift_rates_are_bounded(name: str) -> None:
    with pytest.raises(ActuatorConfigError, match=name):
        load_actuator("default").replace(**{name: 0.5})


def test_start_time_must_be_finite() -> None:
    with pytest.raises(PlantInputError):
        StepperPlant(load_actuator("default"), start_time_s=math.nan)
