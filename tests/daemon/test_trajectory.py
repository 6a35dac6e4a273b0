"""Trajectories: bounded f and df/dt, exact end at rest, any start, the landing."""

from __future__ import annotations

import math

import numpy as np
import pytest

from piezo_ilc.service.axis.trajectory import Bounds, Trajectory, plan_move, plan_stop
from piezo_ilc.service.errors import TrajectoryError

BOUNDS = Bounds(21.0, 200.0, landing_hz=1.0, landing_rate_hz_per_s=5.0)
PLAIN = Bounds(21.0, 200.0)  # no landing: a trapezoid


def _check(trajectory: Trajectory, bounds: Bounds, f0: float, target: float) -> None:
    t = np.linspace(0.0, trajectory.duration_s + 0.01, 20_001)
    s, f = trajectory.sample(t)
    assert s[-1] == pytest.approx(target, abs=1e-9)
    assert f[-1] == 0.0
    assert f[0] == pytest.approx(f0)
    # never faster than the bound, unless braking down from a faster start
    assert np.max(np.abs(f)) <= max(bounds.max_hz, abs(f0)) + 1e-9
    rates = [abs(seg.rate_hz_per_s) for seg in trajectory.segments]
    assert max(rates, default=0.0) <= bounds.max_rate_hz_per_s + 1e-9
    # s is the integral of f (trapezoid on a fine grid), continuous everywhere
    integral = s[0] + np.concatenate(([0.0], np.cumsum(0.5 * (f[1:] + f[:-1]) * np.diff(t))))
    np.testing.assert_allclose(s, integral, atol=1e-5)  # trapezoid rule at the kinks
    assert np.max(np.abs(np.diff(s))) < 0.01


@pytest.mark.parametrize("bounds", [BOUNDS, PLAIN])
@pytest.mark.parametrize(
    ("start", "f0", "target"),
    [
        (0.0, 0.0, 26.5),  # a long move: ramp, cruise, brake, land
        (0.0, 0.0, -26.5),
        (3.0, 0.0, 3.2),  # short: never reaches the bound
        (0.0, 10.0, 40.0),  # already moving towards the target
        (0.0, 21.0, 0.5),  # too fast to stop in time: brakes, comes back
        (0.0, -15.0, 10.0),  # moving away first
        (0.0, 40.0, 100.0),  # faster than the bound: braked down to it
        (5.0, 0.0, 5.0),  # nowhere to go
    ],
)
def test_moves_end_at_rest_on_target_within_bounds(
    bounds: Bounds, start: float, f0: float, target: float
) -> None:
    _check(plan_move(start, f0, target, bounds), bounds, f0, target)


def test_a_long_move_cruises_at_the_bound_and_lands_gently() -> None:
    trajectory = plan_move(0.0, 0.0, 26.5, BOUNDS)
    assert trajectory.peak_hz == pytest.approx(21.0)
    last = trajectory.segments[-1]
    assert last.start_hz == pytest.approx(1.0)
    assert abs(last.rate_hz_per_s) == pytest.approx(5.0)
    # the time-optimal trapezoid plus the landing's extra time, no more
    plain = plan_move(0.0, 0.0, 26.5, PLAIN)
    assert plain.duration_s < trajectory.duration_s < plain.duration_s + 0.25


def test_stop_brakes_then_lands() -> None:
    stop = plan_stop(2.0, -21.0, BOUNDS)
    assert stop.end_cycles == pytest.approx(2.0 - BOUNDS.stopping_cycles(21.0))
    assert stop.duration_s == pytest.approx(20.0 / 200.0 + 1.0 / 5.0)
    assert plan_stop(2.0, 0.0, BOUNDS).segments == ()


@pytest.mark.parametrize("bad", [math.nan, math.inf])
def test_non_finite_end_points_are_refused(bad: float) -> None:
    with pytest.raises(TrajectoryError, match="finite"):
        plan_move(0.0, 0.0, bad, BOUNDS)


def test_bounds_are_checked() -> None:
    with pytest.raises(TrajectoryError):
        Bounds(0.0, 200.0)
    with pytest.raises(TrajectoryError):
        Bounds(21.0, -1.0)
    with pytest.raises(TrajectoryError):
        Bounds(21.0, 200.0, landing_hz=-1.0)
