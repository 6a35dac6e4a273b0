"""Step-frequency trajectories: from where the actuator is to where it must stop. Pure.

A trajectory is planned in the commutation-angle domain, in cycles (α / 2π): position
``s(t)`` [cycles], step frequency ``f(t) = ds/dt`` [Hz] and its rate ``df/dt`` [Hz/s].
It is the time-optimal profile under ``|f| <= f_max`` and ``|df/dt| <= a_max`` from any
initial (s₀, f₀) to a stop at s₁: accelerate (or brake) to a peak frequency, cruise,
brake to zero at the target; a start moving away from the target, or too fast to stop
before it, brakes first and comes back. Piecewise constant df/dt, so sampling is exact.

Every guard is NaN-safe (written ``not (x <= bound)``, so a NaN fails it) and every
input is bounded (the f and df/dt bounds between a minimum that ends a move in bounded
time and the protocol's maximum, positions and the start speed within physical ranges):
a plan is finite, never faster than its bound (but while braking down from a faster
start), never accelerates away from its target, and ends at rest on the target; anything
else is a TrajectoryError naming the value, never a plan.

No jerk limit: the board applies f_α as a staircase at its control tick anyway, and the
mover of a stepper has no inertia that a step in df/dt would excite; what a bounded df/dt
buys (a rate change slow against the creep time constant, so the learned α → y map holds
while the speed changes) is kept.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
import numpy.typing as npt

from piezo_ilc.service.api.models import (
    MAX_STEP_FREQUENCY_HZ,
    MIN_MOTION_STEP_FREQUENCY_HZ,
    MIN_STEP_RATE_HZ_PER_S,
)
from piezo_ilc.service.errors import TrajectoryError

FloatArray = npt.NDArray[np.float64]

# The slowest landing: below it a landing is no landing (0).
MIN_LANDING_HZ = 1e-3
# A distance or a duration below this is nothing to plan (0.1 ppm of a cycle; 1 ns).
DISTANCE_EPS_CYCLES = 1e-7
DURATION_EPS_S = 1e-9
# The end point is exact to this (a rounding left over is shifted into the last segment).
END_TOLERANCE_CYCLES = 1e-6
# Where a plan may start or end [cycles]: 1e8 cycles is 190 m at κ = 3e-7 m/rad, far beyond
# any travel, and keeps float rounding (1e8 · 2.2e-16) far below END_TOLERANCE_CYCLES.
MAX_POSITION_CYCLES = 1e8
# The fastest start a plan brakes down from [Hz]: twice what the protocol can command.
MAX_START_HZ = 2.0 * MAX_STEP_FREQUENCY_HZ
MAX_RATE_HZ_PER_S = 100_000.0  # the configuration's bound of df/dt


@dataclass(frozen=True)
class Segment:
    """Constant df/dt over ``duration_s`` from (``start_cycles``, ``start_hz``)."""

    duration_s: float
    start_cycles: float
    start_hz: float
    rate_hz_per_s: float

    @property
    def end_hz(self) -> float:
        return self.start_hz + self.rate_hz_per_s * self.duration_s

    @property
    def end_cycles(self) -> float:
        t = self.duration_s
        return self.start_cycles + self.start_hz * t + 0.5 * self.rate_hz_per_s * t * t


@dataclass(frozen=True)
class Trajectory:
    """Piecewise-constant df/dt from time 0; after the last segment it rests at its end."""

    segments: tuple[Segment, ...]
    start_cycles: float

    @property
    def duration_s(self) -> float:
        return sum(s.duration_s for s in self.segments)

    @property
    def end_cycles(self) -> float:
        return self.segments[-1].end_cycles if self.segments else self.start_cycles

    @property
    def peak_hz(self) -> float:
        """Largest |f| along the trajectory."""
        values = [abs(s.start_hz) for s in self.segments] + [abs(s.end_hz) for s in self.segments]
        return max(values, default=0.0)

    def sample(self, t: float | npt.ArrayLike) -> tuple[FloatArray, FloatArray]:
        """Position [cycles] and f [Hz] at times ``t`` [s] (held at the ends).

        Parameters
        ----------
        t : float or array_like
            Time since the trajectory's start [s].

        Returns
        -------
        (numpy.ndarray, numpy.ndarray)
            s(t) [cycles] and f(t) [Hz], shaped like ``t``.
        """
        times = np.asarray(t, dtype=np.float64)
        s = np.full(times.shape, self.end_cycles)
        f = np.zeros(times.shape)
        if not self.segments:
            return s, f
        first = self.segments[0]
        before = times <= 0.0
        s[before] = first.start_cycles
        f[before] = first.start_hz
        start = 0.0
        for segment in self.segments:
            inside = (times > start) & (times <= start + segment.duration_s)
            tau = times[inside] - start
            s[inside] = (
                segment.start_cycles + segment.start_hz * tau + 0.5 * segment.rate_hz_per_s * tau**2
            )
            f[inside] = segment.start_hz + segment.rate_hz_per_s * tau
            start += segment.duration_s
        return s, f


def _check_range(what: str, value: float, low: float, high: float, unit: str) -> None:
    """TrajectoryError unless low <= value <= high (a NaN is outside every range)."""
    if not (low <= value <= high):
        raise TrajectoryError(
            f"{what} must be finite and within [{low:g}, {high:g}] {unit}, got {value!r}")


def _ramp(start_cycles: float, start_hz: float, end_hz: float, rate: float) -> Segment:
    """From start_hz to end_hz at |df/dt| = rate."""
    duration = abs(end_hz - start_hz) / rate
    signed = math.copysign(rate, end_hz - start_hz) if duration > 0.0 else 0.0
    return Segment(duration, start_cycles, start_hz, signed)


@dataclass(frozen=True)
class Bounds:
    """What a trajectory may do: |f| <= max_hz, |df/dt| <= max_rate; it lands: the last
    part of every stop runs from ``landing_hz`` to rest at the gentler ``landing_rate``.

    The landing makes a late set-point harmless where it matters most: one board tick
    late at the end of a stop is one tick at ``landing_hz`` or less (at 1 Hz and κ =
    3e-7 m/rad, 19 nm), not at whatever the fast brake had reached.
    """

    max_hz: float
    max_rate_hz_per_s: float
    landing_hz: float = 0.0  # 0: no landing, a plain trapezoid
    landing_rate_hz_per_s: float = 1.0

    def __post_init__(self) -> None:
        # minimums that end every ramp and cruise in bounded time; maximums of the protocol
        _check_range("the step frequency bound", self.max_hz, MIN_MOTION_STEP_FREQUENCY_HZ,
                     MAX_STEP_FREQUENCY_HZ, "Hz")
        _check_range("the df/dt bound", self.max_rate_hz_per_s, MIN_STEP_RATE_HZ_PER_S,
                     MAX_RATE_HZ_PER_S, "Hz/s")
        _check_range("the landing frequency", self.landing_hz, 0.0, MAX_STEP_FREQUENCY_HZ, "Hz")
        if 0.0 < self.landing_hz < MIN_LANDING_HZ:
            # a landing this slow lasts less than a nanosecond: its ramp would vanish and the
            # plan end short of rest
            raise TrajectoryError(
                f"the landing frequency {self.landing_hz!r} Hz must be finite and within 0 "
                f"(no landing) or [{MIN_LANDING_HZ:g}, {MAX_STEP_FREQUENCY_HZ:g}] Hz")
        _check_range("the landing df/dt", self.landing_rate_hz_per_s, MIN_STEP_RATE_HZ_PER_S,
                     MAX_RATE_HZ_PER_S, "Hz/s")

    def stopping_cycles(self, speed_hz: float) -> float:
        """Distance [cycles] a stop from |f| = ``speed_hz`` needs (>= 0)."""
        u = abs(speed_hz)
        f_l, a, a_l = self.landing_hz, self.max_rate_hz_per_s, self.landing_rate_hz_per_s
        if u > f_l:
            return (u * u - f_l * f_l) / (2.0 * a) + f_l * f_l / (2.0 * a_l)
        return u * u / (2.0 * a_l)

    def peak_hz(self, start_hz: float, distance: float) -> float:
        """The highest speed of a ramp from ``start_hz`` (>= 0, towards the target) and a
        stop within ``distance`` [cycles] (no cruise), before the max_hz bound."""
        f_l, a, a_l = self.landing_hz, self.max_rate_hz_per_s, self.landing_rate_hz_per_s
        landing = f_l * f_l / (2.0 * a_l)
        # (p² − u0²)/2a + (p² − f_l²)/2a + landing = distance, when p >= f_l
        squared = a * (distance - landing) + 0.5 * (start_hz**2 + f_l * f_l)
        if squared >= f_l * f_l:
            return math.sqrt(squared)
        # (p² − u0²)/2a + p²/2a_l = distance, when p < f_l
        return math.sqrt((2.0 * a * distance + start_hz**2) / (1.0 + a / a_l))

    def stop_segments(self, start_cycles: float, start_hz: float) -> list[Segment]:
        """Brake from ``start_hz`` to rest: fast to the landing speed, then gently."""
        segments: list[Segment] = []
        s, f = start_cycles, start_hz
        if abs(f) > self.landing_hz:
            fast = _ramp(s, f, math.copysign(self.landing_hz, f), self.max_rate_hz_per_s)
            segments.append(fast)
            s, f = fast.end_cycles, fast.end_hz
        if f != 0.0:
            segments.append(_ramp(s, f, 0.0, self.landing_rate_hz_per_s))
        return [seg for seg in segments if seg.duration_s > DURATION_EPS_S]


def plan_stop(start_cycles: float, start_hz: float, bounds: Bounds) -> Trajectory:
    """Brake from ``start_hz`` to rest as fast as the bounds allow (where it stops is
    where the trajectory ends)."""
    _check_start(start_cycles, start_hz)
    return _checked(Trajectory(tuple(bounds.stop_segments(start_cycles, start_hz)),
                               start_cycles), bounds, start_hz, None)


def _check_start(start_cycles: float, start_hz: float) -> None:
    _check_range("the trajectory's start", start_cycles, -MAX_POSITION_CYCLES,
                 MAX_POSITION_CYCLES, "cycles")
    _check_range("the trajectory's start speed", start_hz, -MAX_START_HZ, MAX_START_HZ, "Hz")


def plan_move(
    start_cycles: float, start_hz: float, target_cycles: float, bounds: Bounds
) -> Trajectory:
    """The fastest stop at ``target_cycles`` within the bounds, from any start.

    Parameters
    ----------
    start_cycles, start_hz : float
        Where the trajectory starts [cycles] and at which step frequency [Hz] (any sign,
        may exceed ``bounds.max_hz``: it is braked down first).
    target_cycles : float
        Where it ends at rest [cycles].
    bounds : Bounds
        f and df/dt bounds and the landing.

    Returns
    -------
    Trajectory
        A brake to rest (only when moving away from the target, or too fast to stop
        before it), a ramp to the peak, a cruise, a brake and the landing.
    """
    _check_start(start_cycles, start_hz)
    _check_range("the trajectory's target", target_cycles, -MAX_POSITION_CYCLES,
                 MAX_POSITION_CYCLES, "cycles")
    a = bounds.max_rate_hz_per_s
    segments: list[Segment] = []
    s, f = start_cycles, start_hz
    remaining = target_cycles - s
    if abs(remaining) < DISTANCE_EPS_CYCLES and abs(f) < DISTANCE_EPS_CYCLES:
        return Trajectory((), start_cycles)
    towards = f == 0.0 or math.copysign(1.0, f) == math.copysign(1.0, remaining)
    overshoots = bounds.stopping_cycles(f) > abs(remaining) + DISTANCE_EPS_CYCLES
    if f != 0.0 and (not towards or overshoots):
        # moving away from the target, or unable to stop before it: brake to rest first
        segments += bounds.stop_segments(s, f)
        if segments:
            s, f = segments[-1].end_cycles, 0.0
        remaining = target_cycles - s
    direction = math.copysign(1.0, remaining) if remaining != 0.0 else math.copysign(1.0, f)
    u0 = direction * f  # speed towards the target, >= 0 here
    if u0 > bounds.max_hz:
        # too fast: brake to the bound (its distance never overshoots: checked above)
        slow = _ramp(s, f, direction * bounds.max_hz, a)
        segments.append(slow)
        s, f, u0 = slow.end_cycles, direction * bounds.max_hz, bounds.max_hz
    distance = abs(target_cycles - s)
    peak = max(u0, min(bounds.max_hz, bounds.peak_hz(u0, distance)))
    up = _ramp(s, f, direction * peak, a)
    if up.duration_s > DURATION_EPS_S:
        segments.append(up)
    s = up.end_cycles
    cruise_cycles = distance - abs(up.end_cycles - up.start_cycles) - bounds.stopping_cycles(peak)
    cruise_s = cruise_cycles / peak if cruise_cycles > 0.0 and peak > 0.0 else 0.0
    if cruise_s > DURATION_EPS_S:
        cruise = Segment(cruise_s, s, direction * peak, 0.0)
        segments.append(cruise)
        s = cruise.end_cycles
    segments += bounds.stop_segments(s, direction * peak)
    if not segments:
        return Trajectory((), start_cycles)
    return _checked(_ending_at(segments, start_cycles, target_cycles), bounds, start_hz,
                    target_cycles)


def _ending_at(segments: list[Segment], start: float, target: float) -> Trajectory:
    """The plan with its last segment's start shifted by the rounding left (sub-nm)."""
    trajectory = Trajectory(tuple(segments), start)
    error = target - trajectory.end_cycles
    if not abs(error) <= END_TOLERANCE_CYCLES:
        raise TrajectoryError(f"planner missed the target by {error:.3g} cycles (a bug)")
    last = segments[-1]
    fixed = Segment(last.duration_s, last.start_cycles + error, last.start_hz, last.rate_hz_per_s)
    return Trajectory((*segments[:-1], fixed), start)


def _checked(
    trajectory: Trajectory, bounds: Bounds, start_hz: float, target_cycles: float | None
) -> Trajectory:
    """``trajectory`` if it keeps the promises of the module docstring, else
    TrajectoryError (a bug of the planner; never a plan that walks on a NaN).

    Per segment: finite numbers, |df/dt| within the bounds, |f| within the bound or (while
    braking from a faster start) within the start speed, and f accelerating or cruising
    only towards the target. The whole: ends at rest (on the target of a move).
    """
    allowed_hz = max(bounds.max_hz, abs(start_hz)) * (1.0 + 1e-12)
    allowed_rate = max(bounds.max_rate_hz_per_s, bounds.landing_rate_hz_per_s) * (1.0 + 1e-12)
    for segment in trajectory.segments:
        numbers = (segment.duration_s, segment.start_cycles, segment.start_hz,
                   segment.rate_hz_per_s, segment.end_hz, segment.end_cycles)
        if not all(math.isfinite(value) for value in numbers):
            raise TrajectoryError(f"planned a segment with a non-finite value: {segment}")
        if not (segment.duration_s >= 0.0 and abs(segment.rate_hz_per_s) <= allowed_rate):
            raise TrajectoryError(f"planned a segment beyond the df/dt bound: {segment}")
        if not max(abs(segment.start_hz), abs(segment.end_hz)) <= allowed_hz:
            raise TrajectoryError(f"planned a segment beyond the f bound: {segment}")
        speeding_up = abs(segment.end_hz) > abs(segment.start_hz) or (
            segment.rate_hz_per_s == 0.0 and segment.start_hz != 0.0)
        if speeding_up and target_cycles is not None:
            towards = target_cycles - segment.start_cycles
            f = segment.end_hz if segment.end_hz != 0.0 else segment.start_hz
            if not f * towards > 0.0:
                raise TrajectoryError(f"planned a segment walking away from the target "
                                      f"{target_cycles} cycles: {segment}")
    last = trajectory.segments[-1] if trajectory.segments else None
    if last is not None and not abs(last.end_hz) <= DISTANCE_EPS_CYCLES:
        raise TrajectoryError(f"planned a trajectory that does not end at rest: {last}")
    return trajectory
