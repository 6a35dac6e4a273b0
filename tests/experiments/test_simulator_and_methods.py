"""Experiments on the real simulator and learning core, with small trials."""

from __future__ import annotations

import numpy as np
import pytest

from piezo_ilc.service.experiments.errors import MethodConfigError, TrialDataError
from piezo_ilc.service.experiments.hysteresis import HysteresisFeedForward, HysteresisModel
from piezo_ilc.service.experiments.methods import (
    AlphaDomainILC,
    NoLearning,
    RateAwareILC,
    TimeDomainILC,
)
from piezo_ilc.service.experiments.runner import NoiseFloors, run_campaign, run_side_by_side
from piezo_ilc.service.experiments.simulator import PlantSimulator
from piezo_ilc.service.experiments.trial import Command, KnotSet
from piezo_ilc.service.learning import LearningConfig, RateAwareConfig, blended_output
from piezo_ilc.sim_bus.plant import load_actuator, run_trial


@pytest.fixture(scope="module")
def simulator() -> PlantSimulator:
    return PlantSimulator("default")


def _fourier(simulator: PlantSimulator, **kwargs: object) -> AlphaDomainILC:
    design = simulator.design
    config = LearningConfig(design=design, learning_gain=1.0 / design.shear_gain, **kwargs)
    return AlphaDomainILC("fourier", config)


def test_zero_offset_path_is_run_trial_bit_for_bit(simulator: PlantSimulator) -> None:
    tables = simulator.nominal_volts
    with_offset = simulator.run(Command(tables, np.zeros(3000)), 7.0, 0.3, seed=11)
    record = run_trial(simulator.params, tables, 7.0, 0.3, seed=11)
    np.testing.assert_array_equal(with_offset.alpha, record.alpha)
    np.testing.assert_array_equal(with_offset.position, record.position_measured)
    plain = simulator.run(Command(tables), 7.0, 0.3, seed=11)
    np.testing.assert_array_equal(plain.position, record.position_measured)


def test_offset_of_wrong_length_is_refused(simulator: PlantSimulator) -> None:
    with pytest.raises(TrialDataError):
        simulator.run(Command(simulator.nominal_volts, np.zeros(10)), 7.0, 0.3, seed=0)


def test_unknown_actuator_is_a_trial_data_error() -> None:
    with pytest.raises(TrialDataError):
        PlantSimulator("no-such-actuator")


def test_learning_reaches_the_floor_and_time_ilc_breaks_on_a_rate_change(
    simulator: PlantSimulator,
) -> None:
    design = simulator.design
    schedule = [10.0, 10.0, 10.0, 17.0]
    time_ilc = TimeDomainILC(simulator.nominal_volts, 1.0 / design.shear_gain,
                             design.step_size, design.voltage_max)
    nominal, fourier, time_domain = run_side_by_side(
        [NoLearning(simulator.nominal_volts), _fourier(simulator, harmonics=50), time_ilc],
        simulator, schedule, 0.4, seed=5,
    )
    assert nominal.floor_ratios()[0] > 4.0
    assert np.all(fourier.floor_ratios()[1:] < 1.6)
    assert time_domain.floor_ratios()[2] < 2.0  # works while f_α stays the same
    assert time_domain.floor_ratios()[3] > 3.0 * fourier.floor_ratios()[3]
    # Only the slope term removes the slope mismatch from the full error.
    assert fourier.series("rms_error")[2] < 0.2 * nominal.series("rms_error")[2]


def test_rbf_variant_learns_the_trend_deviation(simulator: PlantSimulator) -> None:
    from piezo_ilc.service.learning import LearningConfig

    design = simulator.design
    config = LearningConfig(design=design, learning_gain=1.0 / design.shear_gain,
                            harmonics=0, rbf_count=64, slope=False)
    detrended = AlphaDomainILC("rbf", config, learn_trend_deviation=True)
    campaign = run_campaign(detrended, simulator, [10.0] * 3, 0.4, seed=2)
    assert np.all(campaign.floor_ratios()[1:] < 2.0)
    # the periodic basis cannot remove the slope: RMS(e) stays at the nominal level
    assert campaign.series("rms_error")[2] > 0.5 * campaign.series("rms_error")[0]


def test_hysteresis_inverse_solves_the_model() -> None:
    model = HysteresisModel(0.25, (10.0, 20.0, 40.0))
    angles = 2 * np.pi * np.arange(256) / 256
    target = 150.0 * np.sin(angles) + 20.0 * np.cos(3 * angles)
    inverse = model.inverse(target)
    np.testing.assert_allclose(model.periodic_response(inverse), target, rtol=0, atol=1e-5)
    assert np.max(np.abs(inverse - target)) > 1.0  # it is not the identity
    identity = HysteresisModel(0.0, (10.0,))
    np.testing.assert_array_equal(identity.inverse(target), target)
    with pytest.raises(MethodConfigError):
        HysteresisModel(1.2, (10.0,))
    with pytest.raises(MethodConfigError):
        model.inverse(np.full(8, np.nan))


def test_feed_forward_changes_shears_only_and_helps_the_first_trial() -> None:
    simulator = PlantSimulator("stiff-hysteretic")
    model = HysteresisModel.simple_for(load_actuator("stiff-hysteretic"))
    wrapped = HysteresisFeedForward(NoLearning(simulator.nominal_volts), model)
    command = wrapped.command(100)
    np.testing.assert_array_equal(command.tables_volts[:2], simulator.nominal_volts[:2])
    assert np.max(np.abs(command.tables_volts[2:] - simulator.nominal_volts[2:])) > 1.0
    nominal, feed_forward = run_side_by_side(
        [NoLearning(simulator.nominal_volts), wrapped], simulator, [5.0], 0.4, seed=3
    )
    assert feed_forward.floor_ratios()[0] < 0.9 * nominal.floor_ratios()[0]


def test_a_trial_the_learner_refuses_is_a_trial_data_error(simulator: PlantSimulator) -> None:
    with pytest.raises(TrialDataError, match="could not learn from trial 0"):
        run_campaign(_fourier(simulator), simulator, [1.0], 0.5, seed=0)  # half a cycle


def test_noise_floors_depend_on_the_step_frequency(simulator: PlantSimulator) -> None:
    floors = NoiseFloors(simulator)
    slow = floors.get(1.0, 1.1, seed=9)
    fast = floors.get(21.0, 1.1, seed=9)
    assert slow != fast
    assert floors.get(1.0, 1.1, seed=9) == slow


def test_a_knot_command_runs_the_boards_blend(simulator: PlantSimulator) -> None:
    nominal = simulator.nominal_volts
    other = nominal.copy()
    other[2:] *= 1.02  # a steeper shear at the high knot
    knots = KnotSet(np.array([2.0, 8.0]), np.stack([nominal, other]))
    command = Command(nominal, knots=(knots, knots))
    t = simulator.time_axis(0.3)
    f = np.full(t.shape, 4.0)
    alpha = 2 * np.pi * 4.0 * t
    expected = blended_output(knots.frequencies_hz, knots.tables_volts, alpha, f)
    np.testing.assert_array_equal(simulator.volts_for(command, alpha, f), expected)
    # a single knot is that table at every frequency: the plain table path, bit for bit
    single = Command(nominal, knots=(KnotSet(np.array([5.0]), nominal[np.newaxis]),) * 2)
    plain = simulator.run(Command(nominal), 7.0, 0.3, seed=4)
    np.testing.assert_array_equal(simulator.run(single, 7.0, 0.3, seed=4).position, plain.position)


def test_rate_aware_method_keeps_a_knot_per_frequency(simulator: PlantSimulator) -> None:
    design = simulator.design
    config = RateAwareConfig(LearningConfig(design=design, learning_gain=1.0 / design.shear_gain))
    rate_aware = RateAwareILC("rate-aware", config)
    one_table = _fourier(simulator)
    schedule = [2.0, 2.0, 12.0, 12.0, 2.0]
    one, rate = run_side_by_side([one_table, rate_aware], simulator, schedule, 1.0, seed=2)
    assert [k.frequency_hz for k in rate_aware.state.knots] == [2.0, 12.0]
    # back at 2 Hz the rate-aware model still has its 2 Hz table; one table moved to 12 Hz
    assert rate.series("rms_error")[4] < 0.2 * one.series("rms_error")[4]
    assert rate.floor_ratios()[4] < 1.3
