"""A trial recording checked before anything is learned from it, and its step frequency.

A recording is (time, α, position) sampled time-equidistantly or nearly so (classic CAN
telemetry is dithered: 1…19 board samples apart). Every check names what is wrong in
plain words; the learner calls :func:`trial_samples` before it touches any state.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
import numpy.typing as npt

from piezo_ilc.service.learning.design import TWO_PI
from piezo_ilc.service.learning.errors import (
    ImplausibleTrial,
    InvalidTimeColumn,
    MalformedTrial,
    NonFiniteData,
    NonMonotonicAngle,
)

FloatArray = npt.NDArray[np.float64]

MAX_TRIAL_SAMPLES = 20_000_000  # 33 min at 10 kHz; beyond, a recording is not one trial
# f_α is the slope of α over ±5 ms: 2^16-per-cycle angle quantisation then costs < 0.1 %
# of 1 Hz at 1 kHz telemetry, and a step of f_α is blurred over 10 ms only.
FREQUENCY_SPAN_S = 0.01
# Intervals may vary (dithered telemetry: 0.1…1.9 ms at 1 kHz; lost frames) but an
# interval this many times shorter than the median is a corrupt or duplicated time stamp,
# and this many times longer a recording pieced together from several.
MIN_INTERVAL_RATIO = 1.0 / 100.0
MAX_GAP_RATIO = 1000.0
# A walking actuator steps at a few Hz to a few hundred; outside, the time column is in
# the wrong unit (ms instead of s gives f_α a thousand times too small).
MIN_STEP_FREQUENCY_HZ = 0.1
MAX_STEP_FREQUENCY_HZ = 5e3
# The mover moves κ per radian up to the shear gain error (the update converges only for
# c < 2/γ, i.e. up to 4ĉ at the default gain): outside a factor 4 it is not this actuator
# or not these units.
PLAUSIBLE_STEP_RATIO = 4.0
# e_td of a walking actuator is tens of nm; more than κ·1 rad (0.3 µm by default) is not
# a tracking error but positions unrelated to α.
PLAUSIBLE_DEVIATION_RAD = 1.0
_UNIT_HINTS = ((1e9, "nanometres"), (1e6, "micrometres"), (1e3, "millimetres"))


@dataclass(frozen=True)
class TrialSamples:
    """A checked recording.

    Attributes
    ----------
    time_s, alpha, position : (N,) time [s], unwrapped commutation angle [rad], measured
        position [m].
    step_frequency_hz : (N,) f_α = dα/dt / 2π per sample [Hz], negative walking backwards.
    direction : +1 (α increasing) or −1.
    sample_rate_hz : 1 / median interval [Hz].
    """

    time_s: FloatArray
    alpha: FloatArray
    position: FloatArray
    step_frequency_hz: FloatArray
    direction: int
    sample_rate_hz: float

    @property
    def sample_count(self) -> int:
        return int(self.alpha.shape[0])


def _column(values: npt.ArrayLike, name: str) -> FloatArray:
    shape = np.shape(values)
    if len(shape) != 1:
        raise MalformedTrial(f"{name} must be a 1-D array, got shape {shape}")
    if shape[0] > MAX_TRIAL_SAMPLES:
        raise MalformedTrial(
            f"{name} has {shape[0]} samples; a trial has at most {MAX_TRIAL_SAMPLES}"
        )
    try:
        column = np.asarray(values, dtype=np.float64)
    except (TypeError, ValueError) as exc:
        raise MalformedTrial(f"{name} is not an array of numbers: {exc}") from exc
    if not np.all(np.isfinite(column)):
        index = int(np.flatnonzero(~np.isfinite(column))[0])
        raise NonFiniteData(f"{name} is NaN or infinite at sample {index}")
    return column


def step_frequency(
    time_s: FloatArray, alpha: FloatArray, span_s: float = FREQUENCY_SPAN_S
) -> FloatArray:
    """f_α per sample [Hz]: the slope of α over ±span/2 around it (at least a neighbour
    on each side), divided by 2π. Handles uneven sampling; signed."""
    n = time_s.shape[0]
    index = np.arange(n)
    lower = np.searchsorted(time_s, time_s - 0.5 * span_s, side="left")
    upper = np.searchsorted(time_s, time_s + 0.5 * span_s, side="right") - 1
    lower = np.clip(np.minimum(lower, index - 1), 0, n - 1)
    upper = np.clip(np.maximum(upper, index + 1), 0, n - 1)
    frequency: FloatArray = (alpha[upper] - alpha[lower]) / (
        TWO_PI * (time_s[upper] - time_s[lower])
    )
    return frequency


def _check_time(time_s: FloatArray) -> float:
    """The median sample interval [s] of a strictly increasing, consistent time column."""
    steps = np.diff(time_s)
    if np.any(steps <= 0.0):
        k = int(np.flatnonzero(steps <= 0.0)[0]) + 1
        raise InvalidTimeColumn(
            f"time does not increase at sample {k} ({float(time_s[k - 1]):.9g} s, then "
            f"{float(time_s[k]):.9g} s): the time column must be strictly increasing"
        )
    median = float(np.median(steps))
    shortest, longest = float(steps.min()), float(steps.max())
    if shortest < MIN_INTERVAL_RATIO * median:
        k = int(np.argmin(steps)) + 1
        raise InvalidTimeColumn(
            f"sample {k} comes {shortest:.3g} s after the previous one, "
            f"{median / shortest:.0f}x shorter than the median interval {median:.3g} s: "
            "the sample rate is not consistent (corrupt or duplicated time stamps)"
        )
    if longest > MAX_GAP_RATIO * median:
        k = int(np.argmax(steps)) + 1
        raise InvalidTimeColumn(
            f"a gap of {longest:.3g} s before sample {k}, {longest / median:.0f}x the "
            f"median interval {median:.3g} s: one recording must be one trial"
        )
    return median


def _check_angle(alpha: FloatArray) -> int:
    """Direction (+1/−1) of an α that moves monotonically (it may pause, never reverse)."""
    span = float(alpha[-1] - alpha[0])
    if span == 0.0:
        raise NonMonotonicAngle("alpha does not move: the actuator did not step")
    direction = 1 if span > 0.0 else -1
    steps = direction * np.diff(alpha)
    if np.any(steps < 0.0):
        k = int(np.flatnonzero(steps < 0.0)[0]) + 1
        raise NonMonotonicAngle(
            f"alpha reverses at sample {k} ({float(alpha[k - 1]):.9g} -> "
            f"{float(alpha[k]):.9g} rad while "
            f"the trial moves {'forwards' if direction > 0 else 'backwards'}): alpha must "
            "be unwrapped and move in one direction, in time order"
        )
    return direction


def _check_plausible(alpha: FloatArray, position: FloatArray, step_size: float) -> None:
    """Refuse positions that do not move about κ per radian (unit slips, wrong signs)."""
    a = alpha - alpha.mean()
    y = position - position.mean()
    moved = float(a @ y) / float(a @ a)  # least-squares dy/dα [m/rad]
    ratio = moved / step_size
    if not (1.0 / PLAUSIBLE_STEP_RATIO <= ratio <= PLAUSIBLE_STEP_RATIO):
        hint = ""
        for factor, unit in _UNIT_HINTS:
            if 0.3 * factor <= abs(ratio) <= 3.0 * factor:
                hint = f"; positions look like {unit}: they must be in metres"
                break
        if not hint and -PLAUSIBLE_STEP_RATIO <= ratio <= -1.0 / PLAUSIBLE_STEP_RATIO:
            hint = "; the mover moves against alpha: the position's sign or alpha is reversed"
        raise ImplausibleTrial(
            f"the mover moved {moved:.4g} m per radian of alpha, {ratio:.4g}x the step size "
            f"{step_size:.4g} m/rad (plausible: {1 / PLAUSIBLE_STEP_RATIO:g}x to "
            f"{PLAUSIBLE_STEP_RATIO:g}x){hint}"
        )
    deviation = y - moved * a
    rms = math.sqrt(float(deviation @ deviation) / deviation.shape[0])
    if rms > PLAUSIBLE_DEVIATION_RAD * step_size:
        raise ImplausibleTrial(
            f"the position deviates {rms:.3g} m RMS from its straight line in alpha, more "
            f"than the step size moves in {PLAUSIBLE_DEVIATION_RAD:g} rad ({step_size:.3g} m): "
            "the positions do not belong to these angles"
        )


def trial_samples(
    time_s: npt.ArrayLike, alpha: npt.ArrayLike, position: npt.ArrayLike, step_size: float
) -> TrialSamples:
    """Check a recording and derive its step frequency.

    Raises
    ------
    MalformedTrial
        Arrays not 1-D, of unequal length, fewer than 2 or more than ``MAX_TRIAL_SAMPLES``
        samples, or not numbers.
    NonFiniteData
        NaN or infinity anywhere.
    InvalidTimeColumn
        Time not strictly increasing, intervals inconsistent, f_α out of range.
    NonMonotonicAngle
        α standing still over the whole trial or reversing.
    ImplausibleTrial
        Positions not moving about κ per radian (unit slip, reversed sign, unrelated data).
    """
    t = _column(time_s, "time")
    a = _column(alpha, "alpha")
    y = _column(position, "position")
    if not (t.shape == a.shape == y.shape):
        raise MalformedTrial(
            f"time, alpha and position must have equal lengths, got {t.shape[0]}, "
            f"{a.shape[0]} and {y.shape[0]}"
        )
    if t.shape[0] < 2:
        raise MalformedTrial(f"a trial needs at least 2 samples, got {t.shape[0]}")
    interval = _check_time(t)
    direction = _check_angle(a)
    frequency = step_frequency(t, a)
    typical = float(np.median(np.abs(frequency)))
    if not MIN_STEP_FREQUENCY_HZ <= typical <= MAX_STEP_FREQUENCY_HZ:
        raise InvalidTimeColumn(
            f"alpha and time give a step frequency of {typical:.4g} Hz, outside "
            f"{MIN_STEP_FREQUENCY_HZ:g}…{MAX_STEP_FREQUENCY_HZ:g} Hz: is the time column "
            "in seconds?"
        )
    _check_plausible(a, y, step_size)
    return TrialSamples(t, a, y, frequency, direction, 1.0 / interval)
