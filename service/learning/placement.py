"""Where a trial's knots go, which of them it can update, and which samples it uses.

One direction at a time, in ln|f_α|. Where the trial dwells, enough samples fall within
the tolerance of one frequency to update a knot; where it ramps, enough fall within a knot
spacing. So the sorted ln|f| values are scanned twice for *dense runs*, consecutive values
(no gap wider than the tolerance) around each of which a window holds ``required_support``
samples: first with a window of the tolerance (dwells; a slow ramp is dense there too),
then, for what is left, with a window of the knot spacing (ramps). The transitions of a
stepped profile are dense in neither.

- A dense run no wider than the tolerance is a dwell: one knot at its median frequency,
  or the existing knot within the tolerance of it.
- A wider run is a ramp region: knots at both ends (or the existing ones within the
  tolerance), the existing and dwell knots inside, and equally spaced knots filling gaps
  wider than the knot spacing.

New knots that the data cannot support are dropped again, one at a time, fewest samples
first: a knot needs ``required_support`` effective samples (Σ of its weights) and, with a
periodic basis, the trial must walk a whole cycle of α on it (weight >= ½). The knot count
of a direction never exceeds ``max_knots``. Existing knots the trial does not support are
left alone, and so are the samples that touch them. A sample within the tolerance of a
knot counts as that knot's (its weights snap to it); between two knots of one ramp region
it gets the board's blend weights. Other samples (transitions between step frequencies,
dwells too short for a knot) are not used: they would update their neighbours through
interpolation weights, which contaminates knots the trial did not visit.
"""

from __future__ import annotations

import itertools
import math
from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np
import numpy.typing as npt

from piezo_ilc.drivers.protocol.constants import SEGMENT_FREQUENCY_SCALE_HZ
from piezo_ilc.service.learning.design import TWO_PI
from piezo_ilc.service.learning.fit import COVERAGE_TOLERANCE
from piezo_ilc.service.learning.knots import knot_weights

FloatArray = npt.NDArray[np.float64]
BoolArray = npt.NDArray[np.bool_]

MIN_KNOT_HZ = 0.01  # knots (and the frequencies samples are placed by) stay in this band
MAX_KNOT_HZ = 5000.0
# New knots are placed on the board's f_alpha grid (1e-4 Hz), so a trial at 10 Hz whose
# estimated f_α is 9.999999999996 Hz makes a knot at 10 Hz.
KNOT_RESOLUTION_HZ = SEGMENT_FREQUENCY_SCALE_HZ


@dataclass(frozen=True)
class KnotPlan:
    """The knots of one direction for one trial.

    Attributes
    ----------
    frequencies_hz : (K,) all knots of the direction after the trial (existing and new
        kept ones), |f| ascending.
    new : (K,) knot created by this trial.
    fitted : (K,) knot updated by this trial.
    support : (K,) effective samples Σ_k w_kj of each knot.
    coverage_cycles : (K,) cycles walked between samples with weight >= ½ [cycles].
    weights : (N, K) knot weights of every sample, snapped within the tolerance.
    used : (N,) samples the fit uses.
    reasons : (K,) why a knot is not updated ('' when it is).
    dropped : what was not created, and why (one line each).
    """

    frequencies_hz: FloatArray
    new: BoolArray
    fitted: BoolArray
    support: FloatArray
    coverage_cycles: FloatArray
    weights: FloatArray
    used: BoolArray
    reasons: tuple[str, ...]
    dropped: tuple[str, ...]


def _on_grid(frequency_hz: float) -> float:
    """A new knot's frequency rounded to ``KNOT_RESOLUTION_HZ``, within the knot band."""
    rounded = round(frequency_hz / KNOT_RESOLUTION_HZ) * KNOT_RESOLUTION_HZ
    return min(max(rounded, MIN_KNOT_HZ), MAX_KNOT_HZ)


def snapped_weights(knots_hz: FloatArray, f_abs: FloatArray, log_tolerance: float) -> FloatArray:
    """The board's knot weights, with every sample within the tolerance of a knot (in
    ln f) given wholly to the nearest such knot."""
    weights = knot_weights(knots_hz, f_abs)
    x = np.log(np.clip(f_abs, MIN_KNOT_HZ, MAX_KNOT_HZ))
    distance = np.abs(x[:, np.newaxis] - np.log(knots_hz)[np.newaxis, :])
    nearest = np.argmin(distance, axis=1)
    close = distance[np.arange(x.shape[0]), nearest] <= log_tolerance
    weights[close] = 0.0
    weights[np.flatnonzero(close), nearest[close]] = 1.0
    return weights


def _merge(existing: list[float], candidates: list[float], log_tolerance: float) -> list[float]:
    """Candidates (ln f) not within the tolerance of an existing knot or of each other."""
    kept: list[float] = []
    for value in sorted(candidates):
        if any(abs(value - e) <= log_tolerance for e in existing + kept):
            continue
        kept.append(value)
    return kept


def _region_candidates(
    lo: float, hi: float, anchors: list[float], log_tolerance: float, log_spacing: float
) -> list[float]:
    """New knot positions (ln f) of a ramp region: its ends unless a knot is within the
    tolerance, and fill knots wherever neighbours are more than the spacing apart."""
    ends = _merge(anchors, [lo, hi], log_tolerance)
    inside = sorted(
        {*ends, *(a for a in anchors if lo - log_tolerance <= a <= hi + log_tolerance)}
    )
    fill: list[float] = []
    for low, high in itertools.pairwise(inside):
        count = math.ceil((high - low) / log_spacing - 1e-9) - 1
        fill.extend(low + (high - low) * (i + 1) / (count + 1) for i in range(max(count, 0)))
    return ends + fill


def _dense_runs(
    values: FloatArray, window: float, required: float, gap: float
) -> list[tuple[int, int]]:
    """Index ranges [i, j) of sorted ``values`` around each of which a centred window of
    width ``window`` holds at least ``required`` values, split at gaps wider than ``gap``."""
    if values.shape[0] == 0:
        return []
    count = np.searchsorted(values, values + 0.5 * window, side="right") - np.searchsorted(
        values, values - 0.5 * window, side="left"
    )
    dense = np.flatnonzero(count >= required)
    if dense.shape[0] == 0:
        return []
    breaks = np.flatnonzero((np.diff(dense) > 1) | (np.diff(values[dense]) > gap)) + 1
    return [(int(run[0]), int(run[-1]) + 1) for run in np.split(dense, breaks)]


def plan_knots(
    existing_hz: Sequence[float],
    f_abs: FloatArray,
    alpha: FloatArray,
    *,
    log_tolerance: float,
    log_spacing: float,
    max_knots: int,
    required_support: float,
    periodic: bool,
) -> KnotPlan:
    """Place, thin and choose the knots of one direction for one trial (module docstring).

    Parameters
    ----------
    existing_hz : knots the direction already has, |f| ascending.
    f_abs : (N,) |f_α| of every sample [Hz].
    alpha : (N,) the samples' angles [rad].
    log_tolerance, log_spacing : ln of the merge tolerance and of the ramp knot spacing.
    max_knots : most knots one direction may hold.
    required_support : effective samples a knot needs to be updated.
    periodic : the basis has periodic families (a knot then needs a whole cycle).
    """
    x = np.log(np.clip(f_abs, MIN_KNOT_HZ, MAX_KNOT_HZ))
    existing = [math.log(f) for f in existing_hz]
    sorted_x = np.sort(x)
    dwells: list[float] = []
    regions: list[tuple[float, float]] = []
    for i, j in _dense_runs(sorted_x, log_tolerance, required_support, log_tolerance):
        lo, hi = float(sorted_x[i]), float(sorted_x[j - 1])
        if hi - lo <= log_tolerance:
            dwells.append(float(np.median(sorted_x[i:j])))
        else:
            regions.append((lo, hi))
    covered = np.zeros(sorted_x.shape[0], dtype=bool)
    for value in dwells:
        covered |= np.abs(sorted_x - value) <= log_tolerance
    for lo, hi in regions:
        covered |= (sorted_x >= lo) & (sorted_x <= hi)
    rest = sorted_x[~covered]
    for i, j in _dense_runs(rest, log_spacing, required_support, log_tolerance):
        lo, hi = float(rest[i]), float(rest[j - 1])
        if hi - lo <= log_tolerance:
            dwells.append(float(np.median(rest[i:j])))
        else:
            regions.append((lo, hi))
    candidates = _merge(existing, dwells, log_tolerance)
    anchors = existing + candidates
    for lo, hi in regions:
        candidates.extend(_region_candidates(lo, hi, anchors, log_tolerance, log_spacing))
    new_positions = _merge(existing, candidates, log_tolerance)
    dropped: list[str] = []

    def evaluate(
        positions: list[float],
    ) -> tuple[FloatArray, BoolArray, FloatArray, FloatArray, FloatArray]:
        # existing knots keep their frequency exactly (exp(log f) is not f)
        entries = sorted(
            [(f, False) for f in existing_hz] + [(_on_grid(math.exp(p)), True) for p in positions]
        )
        knots = np.array([f for f, _ in entries], dtype=np.float64)
        is_new = np.array([flag for _, flag in entries], dtype=bool)
        weights = snapped_weights(knots, f_abs, log_tolerance)
        support = weights.sum(axis=0)
        # cycles walked on each knot: |Δα| between consecutive samples both mostly on it
        mostly = weights >= 0.5
        both = mostly[1:] & mostly[:-1]
        coverage = np.abs(np.diff(alpha)) @ both / TWO_PI
        return knots, is_new, weights, support, coverage

    def shortfall(support: float, coverage: float) -> str:
        if support < required_support:
            return f"{support:.0f} samples, {required_support:.0f} needed"
        if periodic and coverage < 1.0 - COVERAGE_TOLERANCE:
            return f"its samples cover {coverage:.2f} of a cycle, a whole cycle needed"
        return ""

    def no_knots(why: tuple[str, ...]) -> KnotPlan:
        n = x.shape[0]
        return KnotPlan(
            frequencies_hz=np.zeros(0), new=np.zeros(0, dtype=bool),
            fitted=np.zeros(0, dtype=bool), support=np.zeros(0), coverage_cycles=np.zeros(0),
            weights=np.zeros((n, 0)), used=np.zeros(n, dtype=bool), reasons=(),
            dropped=why,
        )

    if not existing_hz and not new_positions:
        n = x.shape[0]
        return no_knots((
            f"no step frequency held long enough for a knot: {n} samples, "
            f"{required_support:.0f} needed within ±{math.expm1(log_tolerance):.0%} of one "
            "frequency",
        ))
    while True:
        knots, is_new, weights, support, coverage = evaluate(new_positions)
        weak = [
            int(j) for j in np.flatnonzero(is_new) if shortfall(support[j], coverage[j])
        ]
        too_many = knots.shape[0] > max_knots
        if not weak and not too_many:
            break
        pool = weak if weak else [int(j) for j in np.flatnonzero(is_new)]
        if not pool:
            break  # only existing knots left: nothing to drop
        j = min(pool, key=lambda k: support[k])
        reason = (
            shortfall(support[j], coverage[j]) if weak
            else f"the direction already holds {max_knots} knots (max_knots)"
        )
        dropped.append(f"no knot at {knots[j]:.4g} Hz: {reason}")
        # knots are sorted and exp is monotone: knot j is new position number j' below
        new_positions = sorted(new_positions)
        del new_positions[int(np.count_nonzero(is_new[:j]))]
        if not existing_hz and not new_positions:  # the last candidate went
            return no_knots(tuple(dropped))
    reasons = tuple(shortfall(support[j], coverage[j]) for j in range(knots.shape[0]))
    fitted = np.array([not r for r in reasons], dtype=bool)
    used = _used_samples(knots, weights, fitted, x, regions, log_tolerance)
    return KnotPlan(
        frequencies_hz=knots,
        new=is_new,
        fitted=fitted,
        support=support,
        coverage_cycles=coverage,
        weights=weights,
        used=used,
        reasons=reasons,
        dropped=tuple(dropped),
    )


def _used_samples(
    knots: FloatArray,
    weights: FloatArray,
    fitted: BoolArray,
    x: FloatArray,
    regions: list[tuple[float, float]],
    log_tolerance: float,
) -> BoolArray:
    """Samples whose weights are all on fitted knots, and that are either snapped to a knot
    or lie between two knots of one ramp region."""
    on_fitted = np.all((weights == 0.0) | fitted[np.newaxis, :], axis=1)
    snapped = np.max(weights, axis=1) == 1.0
    log_knots = np.log(knots)
    below = np.searchsorted(log_knots, x, side="right") - 1
    inside = (below >= 0) & (below + 1 < knots.shape[0])
    low_knot = log_knots[np.clip(below, 0, knots.shape[0] - 1)]
    high_knot = log_knots[np.clip(below + 1, 0, knots.shape[0] - 1)]
    in_region = np.zeros(x.shape[0], dtype=bool)
    for lo, hi in regions:
        in_region |= (low_knot >= lo - log_tolerance) & (high_knot <= hi + log_tolerance)
    used: BoolArray = on_fitted & (snapped | (inside & in_region))
    return used
