"""f_alpha profiles and campaigns: what each trial of an axis runs.

A profile is a list of segments, each linear in time from a start to an end frequency
(constant when they are equal, a ramp otherwise). A trial is a whole number of step
cycles: the profile's durations are scaled so that ``|∫ f_alpha dt|`` is exactly that
number, and the axis ends the trial when the measured alpha has advanced by it.
Frequencies are signed: a negative f_alpha walks backward (α falling). A trial walks one
direction only (every segment of a profile has the sign of the first), so a window is
monotone in α and learns the tables of its direction.
"""

from __future__ import annotations

import dataclasses
import json
import math
from dataclasses import dataclass

import numpy as np
import numpy.typing as npt

from piezo_ilc.service.config import CampaignSettings, ProfileKind
from piezo_ilc.service.errors import ProfileError
from piezo_ilc.service.learning.rate_learner import minimum_trial_cycles
from piezo_ilc.service.learning.rate_model import RateAwareConfig
from piezo_ilc.service.trial_numbers import trial_number


@dataclass(frozen=True)
class ProfileSegment:
    """f_alpha linear in time from ``start_hz`` to ``end_hz`` over ``duration_s``."""

    duration_s: float
    start_hz: float
    end_hz: float

    def __post_init__(self) -> None:
        values = (self.duration_s, self.start_hz, self.end_hz)
        if not all(math.isfinite(v) for v in values):
            raise ProfileError(f"segment values must be finite, got {values}")
        if self.duration_s <= 0.0:
            raise ProfileError(f"segment duration must be > 0, got {values}")
        if self.start_hz == 0.0 or self.end_hz == 0.0 or (self.start_hz > 0.0) != (
            self.end_hz > 0.0
        ):
            raise ProfileError(
                f"segment frequencies must be non-zero and of one sign (one walking "
                f"direction), got {values}"
            )

    @property
    def direction(self) -> int:
        """+1: forward (f_alpha > 0, α rising), -1: backward."""
        return 1 if self.start_hz > 0.0 else -1

    @property
    def cycles(self) -> float:
        """Step cycles walked: |∫ f_alpha dt| over the segment (> 0 either way)."""
        return 0.5 * abs(self.start_hz + self.end_hz) * self.duration_s


@dataclass(frozen=True)
class FAlphaProfile:
    """A piecewise-linear step-frequency profile f_alpha(t), t from 0 at trial start."""

    segments: tuple[ProfileSegment, ...]

    def __post_init__(self) -> None:
        if not self.segments:
            raise ProfileError("a profile needs at least one segment")
        if len({s.direction for s in self.segments}) > 1:
            raise ProfileError(
                "a profile walks one direction: its segments' frequencies must share a sign"
            )

    @classmethod
    def constant(cls, frequency_hz: float, duration_s: float) -> FAlphaProfile:
        return cls((ProfileSegment(duration_s, frequency_hz, frequency_hz),))

    @property
    def duration_s(self) -> float:
        return sum(s.duration_s for s in self.segments)

    @property
    def cycles(self) -> float:
        return sum(s.cycles for s in self.segments)

    @property
    def direction(self) -> int:
        """+1: forward, -1: backward (every segment's)."""
        return self.segments[0].direction

    @property
    def steady(self) -> bool:
        """One constant f_alpha throughout."""
        return len(self.segments) == 1 and self.initial_hz == self.final_hz

    @property
    def mean_hz(self) -> float:
        """Time-averaged f_alpha, signed (cycles per second of the whole profile)."""
        return self.direction * self.cycles / self.duration_s

    @property
    def initial_hz(self) -> float:
        return self.segments[0].start_hz

    @property
    def final_hz(self) -> float:
        return self.segments[-1].end_hz

    def frequency_at(self, t: float | npt.ArrayLike) -> npt.NDArray[np.float64]:
        """f_alpha at times ``t`` [s]; before 0 the first value, after the end the last.

        Parameters
        ----------
        t : float or array_like
            Time since trial start [s].

        Returns
        -------
        numpy.ndarray
            Step frequency [Hz], same shape as ``t``.
        """
        times = [0.0]
        values = [self.segments[0].start_hz]
        for seg in self.segments:
            # A tiny gap keeps knots strictly increasing where one segment jumps to the next.
            start = times[-1]
            if values[-1] != seg.start_hz:
                times.append(start + 1e-12)
                values.append(seg.start_hz)
            times.append(start + seg.duration_s)
            values.append(seg.end_hz)
        return np.interp(np.asarray(t, dtype=np.float64), times, values)

    def scaled_to_cycles(self, cycles: int) -> FAlphaProfile:
        """The same shape, durations scaled so it covers exactly ``cycles`` step cycles."""
        if cycles < 1:
            raise ProfileError(f"a trial needs at least one whole cycle, got {cycles}")
        factor = cycles / self.cycles
        return FAlphaProfile(
            tuple(
                ProfileSegment(s.duration_s * factor, s.start_hz, s.end_hz) for s in self.segments
            )
        )

    def describe(self) -> str:
        """Short human-readable form, e.g. ``10 Hz x 10.0 cyc`` or ``1->10 Hz ramp``."""
        parts = []
        for s in self.segments:
            if s.start_hz == s.end_hz:
                parts.append(f"{s.start_hz:g} Hz {s.duration_s:.3g} s")
            else:
                parts.append(f"{s.start_hz:g}->{s.end_hz:g} Hz ramp {s.duration_s:.3g} s")
        return f"{' | '.join(parts)} ({self.cycles:.4g} cycles)"

    def to_json(self) -> str:
        return json.dumps(
            [[s.duration_s, s.start_hz, s.end_hz] for s in self.segments], separators=(",", ":")
        )

    @classmethod
    def from_json(cls, text: str) -> FAlphaProfile:
        try:
            rows = json.loads(text)
            return cls(tuple(ProfileSegment(float(d), float(a), float(b)) for d, a, b in rows))
        except (ValueError, TypeError) as exc:
            raise ProfileError(f"not a stored profile: {text[:80]!r}") from exc


@dataclass(frozen=True)
class TrialPlan:
    """What trial ``index`` of a campaign runs."""

    index: int
    cycles: int
    profile: FAlphaProfile


class Campaign:
    """Trial plans of a campaign built from ``CampaignSettings`` (pure, no I/O)."""

    def __init__(self, settings: CampaignSettings) -> None:
        self.settings = settings

    @property
    def trial_count(self) -> int:
        return self.settings.trials

    def _shape(self, index: int) -> FAlphaProfile:
        freqs = self.settings.step_frequencies_hz
        n = len(freqs)
        duration = self.settings.min_duration_s
        kind = self.settings.profile
        if kind is ProfileKind.CONSTANT:
            return FAlphaProfile.constant(freqs[index % n], duration)
        if kind is ProfileKind.SEGMENTS:
            rotated = [freqs[(index + k) % n] for k in range(n)]
            return FAlphaProfile(tuple(ProfileSegment(duration / n, f, f) for f in rotated))
        start, end = freqs[index % n], freqs[(index + 1) % n]
        return FAlphaProfile((ProfileSegment(duration, start, end),))

    def plan(self, index: int) -> TrialPlan:
        """Plan of trial ``index`` (0-based; must be below ``trial_count``)."""
        if not 0 <= index < self.trial_count:
            raise IndexError(f"trial index {index} outside 0..{self.trial_count - 1}")
        shape = self._shape(index)
        if self.settings.cycles_per_trial is not None:
            cycles = self.settings.cycles_per_trial
        else:
            # Whole cycles covering at least min_duration_s (1e-9: 10 Hz x 1 s is 10, not 11).
            cycles = max(self.settings.min_cycles, math.ceil(shape.cycles - 1e-9))
        return TrialPlan(index=index, cycles=cycles, profile=shape.scaled_to_cycles(cycles))


def trial_length_problem(
    settings: CampaignSettings, learner: RateAwareConfig, telemetry_rate_hz: float
) -> str | None:
    """Why a trial of ``settings`` is too short to learn from (None: every trial can be).

    Every segment of every distinct trial profile must walk the whole cycles an update
    needs at its slowest f_alpha with ``telemetry_rate_hz`` samples per second
    (:func:`minimum_trial_cycles`); the one rule of ``set`` and of the configuration.
    """
    plans = Campaign(settings)
    for index in range(min(settings.trials, len(settings.step_frequencies_hz))):
        for segment in plans.plan(index).profile.segments:
            slowest = min(segment.start_hz, segment.end_hz, key=abs)
            needed = minimum_trial_cycles(learner, slowest, telemetry_rate_hz)
            if segment.cycles < needed - 1e-9:
                return (
                    f"trial {trial_number(index)} walks {segment.cycles:.3g} cycles at "
                    f"{slowest:g} Hz; "
                    f"an update needs at least {needed} whole cycles there with "
                    f"{telemetry_rate_hz:g} Hz telemetry (its parameter noise would exceed "
                    "what the data supports)"
                )
    return None


# Between trials the board walks on (walk-through) while a trial is learned and the next
# tables go in: at most this long at the next trial's f, plus its lead-in, counted as
# travel a campaign needs beyond its trials' own cycles.
BETWEEN_TRIALS_ALLOWANCE_S = 1.0
LEAD_IN_ALLOWANCE_CYCLES = 0.5


def travel_problem(settings: CampaignSettings, start_m: float, step_size_m_per_rad: float,
                   min_position_m: float, max_position_m: float,
                   first_trial: int = 0) -> str | None:
    """Why the campaign cannot be walked from ``start_m`` inside [min, max] (machine
    frame), or None: it fits. Each trial walks its cycles in its direction, with an
    allowance for the walk between trials; the furthest point either way is checked."""
    campaign = Campaign(settings)
    per_cycle = 2.0 * math.pi * step_size_m_per_rad
    position = lowest = highest = start_m
    worst_index = -1
    for index in range(first_trial, campaign.trial_count):
        profile = campaign.plan(index).profile
        reach = position + profile.direction * trial_reach_m(campaign.plan(index), per_cycle)
        if reach > highest or reach < lowest:
            worst_index = index
        lowest, highest = min(lowest, reach), max(highest, reach)
        position += profile.direction * campaign.plan(index).cycles * per_cycle
    if lowest >= min_position_m and highest <= max_position_m:
        return None
    side, edge, far = ((f"max_position_m = {max_position_m:.6g} m", max_position_m, highest)
                       if highest > max_position_m
                       else (f"min_position_m = {min_position_m:.6g} m", min_position_m, lowest))
    return (f"the campaign walks to {far * 1e6:.1f} µm (machine frame; from "
            f"{start_m * 1e6:.1f} µm, by trial {trial_number(worst_index)}), beyond the soft "
            f"limit {side} by {abs(far - edge) * 1e6:.1f} µm: give step frequencies of both "
            "signs (e.g. 1, -1, 10, -10, 21, -21, 17, -17) so it walks back and forth, fewer "
            "trials, or move the stage first")


def turned(profile: FAlphaProfile) -> FAlphaProfile:
    """``profile`` walked the other way (every f_alpha negated)."""
    return FAlphaProfile(tuple(ProfileSegment(s.duration_s, -s.start_hz, -s.end_hz)
                               for s in profile.segments))


def trial_reach_m(plan: TrialPlan, per_cycle_m: float) -> float:
    """How far a trial may take the mover in its direction [m]: its cycles, its lead-in and
    the walk before it (``BETWEEN_TRIALS_ALLOWANCE_S`` at its first f)."""
    allowance = LEAD_IN_ALLOWANCE_CYCLES + BETWEEN_TRIALS_ALLOWANCE_S * abs(
        plan.profile.initial_hz)
    return (plan.cycles + allowance) * per_cycle_m


def inside_travel(plan: TrialPlan, position_m: float, per_cycle_m: float,
                  min_position_m: float, max_position_m: float) -> TrialPlan | None:
    """The trial as planned when it stays inside [min, max] from ``position_m`` (machine
    frame); turned (the other direction: a campaign at the edge walks back) when only
    that fits; None when neither does (the travel is too short for the trial here)."""
    for candidate in (plan, dataclasses.replace(plan, profile=turned(plan.profile))):
        reach = position_m + candidate.profile.direction * trial_reach_m(candidate, per_cycle_m)
        if min_position_m <= reach <= max_position_m:
            return candidate
    return None
