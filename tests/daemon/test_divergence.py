"""DivergenceGuard: growth at comparable frequencies trips it; rate changes do not."""

from __future__ import annotations

import math

import pytest

from piezo_ilc.service.axis.divergence import Divergence, DivergenceGuard

SCHEDULE = (1.0, 10.0, 21.0, 17.0)


def test_converging_campaign_never_trips() -> None:
    guard = DivergenceGuard(growth_tolerance=0.5, window=2)
    for j in range(20):
        rms = 1e-8 * 0.6**j + 1e-10
        assert guard.observe(j, SCHEDULE[j % 4], rms) is None
    assert guard.best_iteration() == 19


def test_rate_dependent_level_is_not_divergence() -> None:
    # e_td converged, but each frequency has its own level (rate effect left over):
    # jumping between frequencies must not count as growth.
    guard = DivergenceGuard(growth_tolerance=0.3, window=2, frequency_match=0.2)
    level = {1.0: 1e-10, 10.0: 3e-10, 21.0: 9e-10, 17.0: 6e-10}
    for j in range(24):
        f = SCHEDULE[j % 4]
        assert guard.observe(j, f, level[f] * (1.0 + 0.01 * (j % 3))) is None


def test_sustained_growth_at_one_frequency_trips_with_best_iteration() -> None:
    guard = DivergenceGuard(growth_tolerance=0.5, window=2)
    values = [4e-9, 2e-9, 1e-9, 2.5e-9, 6e-9]
    results = [guard.observe(j, 10.0, v) for j, v in enumerate(values)]
    assert results[:4] == [None, None, None, None]
    tripped = results[4]
    assert isinstance(tripped, Divergence)
    assert tripped.best_iteration == 2
    assert "10 Hz" in tripped.reason


def test_single_outlier_does_not_trip_with_window_two() -> None:
    guard = DivergenceGuard(growth_tolerance=0.5, window=2)
    for j, v in enumerate([4e-9, 1e-9, 5e-9, 1.1e-9, 1.0e-9]):
        assert guard.observe(j, 10.0, v) is None


def test_growth_across_the_schedule_trips_at_each_frequency() -> None:
    # gamma*c = 2.5: every trial multiplies the error by 1.5, whatever the frequency.
    guard = DivergenceGuard(growth_tolerance=0.5, window=2)
    tripped = None
    for j in range(20):
        tripped = guard.observe(j, SCHEDULE[j % 4], 1e-9 * 1.5**j)
        if tripped is not None:
            break
    assert tripped is not None
    assert tripped.best_iteration in (0, 1, 2, 3)


def test_absolute_tolerance_ignores_noise_floor_wobble() -> None:
    guard = DivergenceGuard(growth_tolerance=0.1, window=2, absolute_tolerance=1e-10)
    for j, v in enumerate([1e-10, 1.5e-10, 1.8e-10, 1.9e-10]):
        assert guard.observe(j, 5.0, v) is None


def test_reset_forgets_history() -> None:
    guard = DivergenceGuard(growth_tolerance=0.5, window=1)
    guard.observe(0, 5.0, 1e-9)
    guard.reset()
    assert guard.observation_count == 0
    assert guard.observe(1, 5.0, 5e-9) is None


@pytest.mark.parametrize(
    ("f", "rms"),
    [(0.0, 1e-9), (-math.inf, 1e-9), (math.nan, 1e-9), (1.0, math.nan), (1.0, -1.0)],
)
def test_bad_observations_are_refused_and_not_recorded(f: float, rms: float) -> None:
    guard = DivergenceGuard()
    with pytest.raises(ValueError):
        guard.observe(0, f, rms)
    assert guard.observation_count == 0


@pytest.mark.parametrize(
    "kwargs",
    [{"growth_tolerance": 0.0}, {"window": 0}, {"frequency_match": -1.0},
     {"absolute_tolerance": math.inf}],
)
def test_bad_parameters(kwargs: dict[str, float]) -> None:
    with pytest.raises(ValueError):
        DivergenceGuard(**kwargs)  # type: ignore[arg-type]


def test_the_history_is_bounded_and_keeps_the_best() -> None:
    """Months of trials and operation windows: memory and the scan per window stay
    bounded (issue 18), the best state (the revert target) is never dropped."""
    guard = DivergenceGuard(growth_tolerance=0.5, window=2, max_history=50)
    assert guard.observe(0, 10.0, 1e-10, state_id=7) is None  # the best, first of all
    for j in range(1, 5000):
        assert guard.observe(j, SCHEDULE[j % 4], 1.2e-10 * (1.0 + 0.01 * (j % 5))) is None
        assert guard.observation_count <= 51
    assert guard.best_iteration() == 0
    tripped = None
    for j in range(5000, 5003):  # then it grows at 10 Hz
        tripped = tripped or guard.observe(j, 10.0, 1e-8)
    assert tripped is not None and tripped.best_state_id == 7


def test_max_history_must_leave_a_reference() -> None:
    with pytest.raises(ValueError, match="max_history"):
        DivergenceGuard(window=2, max_history=2)


def test_backward_trials_are_compared_with_backward_ones_only() -> None:
    """Signed frequencies: -10 Hz runs the backward tables, so a backward trial far above
    the best forward one at 10 Hz is not growth (nor the other way round)."""
    guard = DivergenceGuard(growth_tolerance=0.5, window=1)
    assert guard.observe(0, 10.0, 1e-9) is None
    assert guard.observe(1, -10.0, 4e-9) is None  # first backward: nothing to compare
    assert guard.observe(2, -10.0, 3e-9) is None
    tripped = guard.observe(3, -10.0, 7e-9)
    assert tripped is not None and tripped.best_iteration == 2
