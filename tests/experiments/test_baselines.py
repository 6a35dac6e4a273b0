"""Baselines and runner on a synthetic pure-gain plant (no learning core, no simulator)."""

from __future__ import annotations

import numpy as np
import pytest

from piezo_ilc.drivers.protocol.tables import sample_tables
from piezo_ilc.service.experiments.errors import MethodConfigError, TrialDataError
from piezo_ilc.service.experiments.methods import (
    BinnedCorrection,
    NoLearning,
    TimeDomainILC,
)
from piezo_ilc.service.experiments.runner import run_campaign, run_side_by_side
from piezo_ilc.service.experiments.trial import Command, TrialData, alpha_of_time
from tests.experiments.synthetic import SHEAR_GAIN, STEP_SIZE, SyntheticPlant

GAIN = 1.0 / SHEAR_GAIN


def _time_ilc(plant: SyntheticPlant) -> TimeDomainILC:
    return TimeDomainILC(plant.nominal, GAIN, STEP_SIZE, offset_limit_volts=500.0)


def _binned(plant: SyntheticPlant, bins: int = 256) -> BinnedCorrection:
    return BinnedCorrection(plant.nominal, GAIN, STEP_SIZE, bin_count=bins)


def test_sample_tables_wraps_like_periodic_interp() -> None:
    rng = np.random.default_rng(1)
    tables = rng.normal(size=(4, 64))
    alpha = rng.uniform(-10.0, 30.0, 500)
    grid = 2 * np.pi * np.arange(64) / 64
    expected = np.stack([np.interp(alpha, grid, row, period=2 * np.pi) for row in tables])
    np.testing.assert_allclose(sample_tables(tables, alpha), expected, rtol=0, atol=1e-12)


def test_alpha_of_time_constant_and_profile_agree() -> None:
    t = np.linspace(0.0, 2.0, 2001)
    constant = alpha_of_time(5.0, t)
    profile = alpha_of_time(lambda tt: np.full_like(tt, 5.0), t)
    np.testing.assert_allclose(profile, constant, rtol=1e-12, atol=1e-12)
    ramp = alpha_of_time(lambda tt: 2.0 * tt, t)  # α = 2π t²
    np.testing.assert_allclose(ramp[-1], 2 * np.pi * 4.0, rtol=1e-6)


def test_bad_inputs_raise_specific_errors() -> None:
    with pytest.raises(TrialDataError):
        Command(np.full((4, 8), np.nan))
    with pytest.raises(TrialDataError):
        Command(np.zeros((3, 8)))
    t = np.arange(10.0)
    with pytest.raises(TrialDataError):
        TrialData(t, t, t[:-1], 1.0)
    with pytest.raises(TrialDataError):
        TrialData(t, t, np.where(t > 5, np.nan, t), 1.0)
    with pytest.raises(MethodConfigError):
        TimeDomainILC(np.zeros((4, 8)), float("nan"), STEP_SIZE, 1.0)
    with pytest.raises(MethodConfigError):
        BinnedCorrection(np.zeros((4, 8)), GAIN, STEP_SIZE, bin_count=1)


def test_same_trial_zero_is_identical_for_every_method() -> None:
    plant = SyntheticPlant()
    campaigns = run_side_by_side(
        [NoLearning(plant.nominal), _time_ilc(plant), _binned(plant)],
        plant, [10.0] * 3, 0.5, seed=7,
    )
    first = {c.figures[0].rms_trend_deviation for c in campaigns}
    assert len(first) == 1  # same tables, same seed: same noise, same figure
    assert {c.figures[1].seed for c in campaigns} == {7001}


def test_time_ilc_converges_at_constant_rate_and_breaks_when_rate_changes() -> None:
    plant = SyntheticPlant()
    constant = run_campaign(_time_ilc(plant), plant, [10.0] * 6, 0.5, seed=1)
    ratios = constant.floor_ratios()
    assert ratios[0] > 10.0
    # γc = 1 copies the last trial's noise into the correction: about √2 × the floor
    assert np.all(ratios[2:] < 2.0)
    switched = run_campaign(_time_ilc(plant), plant, [10.0] * 4 + [17.0], 0.5, seed=1)
    nominal = run_campaign(NoLearning(plant.nominal), plant, [17.0], 0.5, seed=1)
    # the correction learned for sample k at 10 Hz lands at another α at 17 Hz
    assert switched.floor_ratios()[-1] > 0.8 * nominal.floor_ratios()[0]


def test_binned_converges_but_keeps_the_slope() -> None:
    plant = SyntheticPlant(slope_mismatch=0.02)
    campaign = run_campaign(_binned(plant), plant, [1.0, 10.0, 21.0, 17.0] * 2, 0.5, seed=2)
    ratios = campaign.floor_ratios()
    assert ratios[0] > 10.0
    assert ratios[-1] < 3.0  # bin means keep 1/√n of the noise plus quantisation
    slope_rms = campaign.series("rms_error")[-1]
    assert slope_rms > 10 * campaign.figures[-1].rms_trend_deviation  # the slope remains


def test_binned_counts_and_fills_empty_bins() -> None:
    plant = SyntheticPlant()
    method = _binned(plant, bins=1024)
    run_campaign(method, plant, [1.0, 1.0], 0.05, seed=3)  # 500 samples for 1024 bins
    assert method.empty_bins_last_trial > 0
    assert np.all(np.isfinite(method.correction_volts))
