"""The planner under arbitrary floats (hypothesis, 10^4 examples per property): every plan
is finite, never faster than its bound (but while braking down from a faster start),
never speeds up away from its target, ends at rest on the target within a bounded time;
everything else is refused with a TrajectoryError, never another exception.

The invariants checked here are written out independently of the planner's own
``_checked`` (which guards the same promises in production): a planner bug must fail
both, and a wrong guard must not hide one. They are the ones the position loop must keep
too (issue 18): |f| <= bound, f of the sign towards the target unless braking, a NaN
anywhere an error, an end in bounded time.
"""

from __future__ import annotations

import math
from collections import Counter

import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from piezo_ilc.service.axis.trajectory import (
    END_TOLERANCE_CYCLES,
    Bounds,
    Trajectory,
    plan_move,
    plan_stop,
)
from piezo_ilc.service.errors import TrajectoryError

# 10^4 examples per property take about 20 s on the shared machine: the slow suite runs
# them (issue 18's figure), the default suite a fifth of them, the same derandomized ones.
FULL_EXAMPLES = 10_000
QUICK_EXAMPLES = 2_000
EXAMPLE_COUNTS = [
    pytest.param(QUICK_EXAMPLES, id="quick"),
    pytest.param(FULL_EXAMPLES, id="full", marks=pytest.mark.slow),
]


def _settings(examples: int) -> settings:
    """Derandomized (the same examples on every run and in CI), no per-example deadline (a
    shared 2-core machine), no example database written into the checkout."""
    return settings(
        max_examples=examples,
        derandomize=True,
        deadline=None,
        database=None,
        suppress_health_check=list(HealthCheck),  # their timing checks fail on a loaded host
    )
SPEED_TOLERANCE = 1e-9  # relative, for |f| against a bound
EDGES = [0.0, -0.0, 5e-324, -5e-324, 1e-300, 1e-12, 1.0, 21.0, 100.0, 1e8, 1e300,
         math.nan, math.inf, -math.inf]


def _wild() -> st.SearchStrategy[float]:
    """Any float at all: NaN, ±inf, subnormals, huge."""
    return st.floats(allow_nan=True, allow_infinity=True, allow_subnormal=True)


def _value(low: float, high: float) -> st.SearchStrategy[float]:
    """Mostly physical values in [low, high], often edges, sometimes anything."""
    physical = st.floats(min_value=low, max_value=high)
    return st.one_of(physical, physical, physical, st.sampled_from(EDGES), _wild())


def _bounds_args() -> st.SearchStrategy[tuple[float, float, float, float]]:
    """Half the time bounds a configuration could hold, else anything (mostly refused)."""
    physical = st.tuples(st.floats(1.0, 100.0), st.floats(1.0, 10_000.0),
                         st.floats(0.0, 30.0), st.floats(1.0, 1_000.0))
    anything = st.tuples(_value(0.0, 100.0), _value(0.0, 10_000.0), _value(0.0, 30.0),
                         _value(0.0, 1_000.0))
    return st.one_of(physical, anything)


def _time_bound(bounds: Bounds, f0: float, distance: float) -> float:
    """A loose upper bound of a plan's duration [s]: braking from f0, a ramp up, a brake
    and the landing each take at most (speed)/(the gentler rate); the rest is covered
    at the bound at least (a cruise happens only at the bound)."""
    gentle = min(bounds.max_rate_hz_per_s, bounds.landing_rate_hz_per_s)
    speeds = bounds.max_hz + abs(f0) + bounds.landing_hz
    braking = f0 * f0 / (2.0 * gentle)
    return 4.0 * speeds / gentle + (distance + braking) / bounds.max_hz + 1e-6


def _check_plan(trajectory: Trajectory, bounds: Bounds, start: float, f0: float,
                target: float | None) -> None:
    allowed = max(bounds.max_hz, abs(f0)) * (1.0 + SPEED_TOLERANCE)
    for segment in trajectory.segments:
        values = [segment.duration_s, segment.start_cycles, segment.start_hz,
                  segment.rate_hz_per_s, segment.end_hz, segment.end_cycles]
        assert all(math.isfinite(v) for v in values), segment
        assert segment.duration_s >= 0.0
        # f is linear in a segment: its ends are its extremes
        assert abs(segment.start_hz) <= allowed and abs(segment.end_hz) <= allowed, segment
        if abs(f0) <= bounds.max_hz:
            assert max(abs(segment.start_hz), abs(segment.end_hz)) <= (
                bounds.max_hz * (1.0 + SPEED_TOLERANCE)), segment
        if target is None:
            continue
        speeding_up = abs(segment.end_hz) > abs(segment.start_hz)
        cruising = segment.rate_hz_per_s == 0.0 and segment.start_hz != 0.0
        if speeding_up or cruising:
            f = segment.end_hz if speeding_up else segment.start_hz
            # walking towards the target from where the segment starts
            assert f * (target - segment.start_cycles) > 0.0, (segment, target)
    s_end, f_end = trajectory.sample(trajectory.duration_s + 1.0)
    assert float(f_end) == 0.0
    if target is not None:
        assert abs(float(s_end) - target) <= END_TOLERANCE_CYCLES + 1e-12 * abs(target)
        assert trajectory.duration_s <= _time_bound(bounds, f0, abs(target - start))
    else:
        assert trajectory.duration_s <= _time_bound(bounds, f0, 0.0)


def _refused_for_its_input(exc: TrajectoryError) -> None:
    """A refusal names an input outside its range, never a plan the planner's own guard
    caught (that would be a planner bug the guard merely hid)."""
    assert "must be finite and within" in str(exc), exc


def _bounds_or_none(args: tuple[float, float, float, float], counts: Counter[str]) -> Bounds | None:
    try:
        return Bounds(*args)
    except TrajectoryError:
        counts["bounds refused"] += 1
        return None


@pytest.mark.parametrize("examples", EXAMPLE_COUNTS)
def test_moves_under_arbitrary_floats_are_bounded_directed_and_end(examples: int) -> None:
    counts: Counter[str] = Counter()

    @_settings(examples)
    @given(bounds_args=_bounds_args(), start=_value(-1e4, 1e4), f0=_value(-150.0, 150.0),
           target=_value(-1e4, 1e4))
    def check(bounds_args: tuple[float, float, float, float], start: float, f0: float,
              target: float) -> None:
        bounds = _bounds_or_none(bounds_args, counts)
        if bounds is None:
            return
        try:
            trajectory = plan_move(start, f0, target, bounds)
        except TrajectoryError as exc:
            counts["move refused"] += 1
            _refused_for_its_input(exc)
            return
        _check_plan(trajectory, bounds, start, f0, target)
        counts["planned"] += 1
        counts["planned from a faster start"] += abs(f0) > bounds.max_hz
        counts["planned moving away first"] += f0 * (target - start) < 0.0

    check()
    print(f"\n{examples} move examples: {dict(counts)}")
    assert counts["planned"] >= examples // 10  # the properties were exercised, not skipped
    assert counts["planned from a faster start"] > 0 and counts["planned moving away first"] > 0


@pytest.mark.parametrize("examples", EXAMPLE_COUNTS)
def test_stops_under_arbitrary_floats_are_bounded_and_end(examples: int) -> None:
    counts: Counter[str] = Counter()

    @_settings(examples)
    @given(bounds_args=_bounds_args(), start=_value(-1e4, 1e4), f0=_value(-150.0, 150.0))
    def check(bounds_args: tuple[float, float, float, float], start: float, f0: float) -> None:
        bounds = _bounds_or_none(bounds_args, counts)
        if bounds is None:
            return
        try:
            trajectory = plan_stop(start, f0, bounds)
        except TrajectoryError as exc:
            counts["stop refused"] += 1
            _refused_for_its_input(exc)
            return
        _check_plan(trajectory, bounds, start, f0, None)
        counts["planned"] += 1

    check()
    print(f"\n{examples} stop examples: {dict(counts)}")
    assert counts["planned"] >= examples // 10


def test_the_issue_cases_are_refused() -> None:
    """The chain of issue 18: a subnormal or tiny bound planned an infinite cruise."""
    for tiny in (5e-324, 1e-300, 0.5):
        try:
            Bounds(tiny, 200.0)
        except TrajectoryError as exc:
            assert "step frequency bound" in str(exc)
        else:
            raise AssertionError(f"Bounds({tiny}) accepted")
    bounds = Bounds(21.0, 200.0, 1.0, 10.0)
    for bad in (math.nan, math.inf, 1e300):
        for args in ((bad, 0.0, 1.0), (0.0, bad, 1.0), (0.0, 0.0, bad)):
            try:
                plan_move(*args, bounds)
            except TrajectoryError as exc:
                assert "finite" in str(exc)
            else:
                raise AssertionError(f"plan_move{args} accepted")
    assert np.isfinite(plan_move(0.0, 0.0, 530.0, bounds).duration_s)
