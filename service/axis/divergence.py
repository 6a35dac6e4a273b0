"""Divergence guard: tell a learning loop that is diverging from the paper's rate effect.

The RMS of the full error jumps whenever f_alpha changes (a rate-dependent slope change
the method does not model), so it is useless for spotting divergence. The RMS of the
trendline deviation e_td (the error minus its best straight line in alpha) removes the
slope, and is compared only between trials at comparable step frequencies, so that any
remaining rate dependence is not mistaken for growth either.

Pure Python, no I/O: the daemon feeds it one trial at a time, and offline experiments
replay a recorded campaign through it.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

# Observations a guard keeps: at the default campaign's 4 frequencies, 250 visits of each.
DEFAULT_MAX_HISTORY = 1000


@dataclass(frozen=True)
class Divergence:
    """Why the guard tripped and which learned state to go back to."""

    reason: str
    best_iteration: int
    best_state_id: int | None = None  # the ledger row of that state, when observed with one


@dataclass(frozen=True)
class _Observation:
    iteration: int
    step_frequency_hz: float
    rms_trend_deviation: float
    state_id: int | None


class DivergenceGuard:
    """Detect sustained growth of RMS(e_td) at comparable step frequencies.

    Parameters
    ----------
    growth_tolerance : float
        Relative growth that counts as worse: a trial is *worse* when its RMS(e_td)
        exceeds ``(1 + growth_tolerance) * best + absolute_tolerance``, where ``best``
        is the lowest RMS(e_td) seen before it at a comparable step frequency.
    window : int
        Number of consecutive worse trials at comparable frequencies needed to trip;
        a single noisy trial never trips the guard when ``window >= 2``.
    frequency_match : float
        Relative tolerance for "comparable": frequencies f1, f2 match when
        ``|f1 - f2| <= frequency_match * max(|f1|, |f2|)``, on signed frequencies, so a
        backward trial is never compared with a forward one (they run different tables)
        unless frequency_match >= 1. Use a large value (e.g. 10) to compare all trials
        of one direction with each other.
    absolute_tolerance : float
        Absolute margin in metres added to the threshold, so fluctuations at the noise
        floor (where the relative test is meaningless) are not counted.
    max_history : int
        Observations kept: the newest ``max_history``, and the best one ever (the state a
        trip reverts to). A daemon running for months observes every trial and
        operation window; each observation scans the history once, so both its memory
        and its time per window stay bounded.

    Notes
    -----
    ``observe`` takes the iteration of the learned state that was *run* in the trial
    (the metrics of a trial measure the tables it ran with, before the update), so
    ``Divergence.best_iteration`` names a state that can be restored directly.
    """

    def __init__(
        self,
        growth_tolerance: float = 0.5,
        window: int = 2,
        frequency_match: float = 0.2,
        absolute_tolerance: float = 0.0,
        max_history: int = DEFAULT_MAX_HISTORY,
    ) -> None:
        if not (math.isfinite(growth_tolerance) and growth_tolerance > 0.0):
            raise ValueError(f"growth_tolerance must be finite and > 0, got {growth_tolerance}")
        if window < 1:
            raise ValueError(f"window must be >= 1, got {window}")
        if not (math.isfinite(frequency_match) and frequency_match >= 0.0):
            raise ValueError(f"frequency_match must be finite and >= 0, got {frequency_match}")
        if not (math.isfinite(absolute_tolerance) and absolute_tolerance >= 0.0):
            raise ValueError(
                f"absolute_tolerance must be finite and >= 0, got {absolute_tolerance}"
            )
        if max_history < window + 1:
            raise ValueError(f"max_history must be > window ({window}), got {max_history}")
        self.max_history = max_history
        self.growth_tolerance = growth_tolerance
        self.window = window
        self.frequency_match = frequency_match
        self.absolute_tolerance = absolute_tolerance
        self._history: list[_Observation] = []
        self._best: _Observation | None = None  # the lowest RMS(e_td) since the reset

    def reset(self) -> None:
        """Forget every observation (after a revert, growth is measured afresh)."""
        self._history.clear()
        self._best = None

    def _remember(self, observation: _Observation) -> None:
        """Append ``observation``; beyond ``max_history`` drop the oldest but the best."""
        self._history.append(observation)
        if self._best is None or observation.rms_trend_deviation < self._best.rms_trend_deviation:
            self._best = observation
        if len(self._history) > self.max_history:
            oldest = 1 if self._history[0] is self._best else 0
            del self._history[oldest]

    @property
    def observation_count(self) -> int:
        """Number of trials observed since construction or the last reset."""
        return len(self._history)

    def _comparable(self, f1: float, f2: float) -> bool:
        return abs(f1 - f2) <= self.frequency_match * max(abs(f1), abs(f2))

    def best_iteration(self) -> int | None:
        """Iteration with the lowest RMS(e_td) seen so far (any frequency), or None."""
        return None if self._best is None else self._best.iteration

    def observe(
        self,
        iteration: int,
        step_frequency_hz: float,
        rms_trend_deviation: float,
        state_id: int | None = None,
    ) -> Divergence | None:
        """Record one trial; return a ``Divergence`` when the guard trips, else None.

        Parameters
        ----------
        iteration : int
            Learned-state iteration that ran in this trial.
        step_frequency_hz : float
            Representative (mean) f_alpha of the trial, signed (< 0: backward), non-zero.
        rms_trend_deviation : float
            RMS(e_td) of the trial [m], finite and >= 0.
        state_id : int, optional
            Ledger row of the state that ran, so a trip can name the row to restore.

        Raises
        ------
        ValueError
            On a non-finite or negative RMS or a zero frequency (the observation is not
            recorded).
        """
        if not (math.isfinite(step_frequency_hz) and step_frequency_hz != 0.0):
            raise ValueError(
                f"step_frequency_hz must be finite and non-zero, got {step_frequency_hz}"
            )
        if not (math.isfinite(rms_trend_deviation) and rms_trend_deviation >= 0.0):
            raise ValueError(
                f"rms_trend_deviation must be finite and >= 0, got {rms_trend_deviation}"
            )
        current = _Observation(iteration, step_frequency_hz, rms_trend_deviation, state_id)
        self._remember(current)
        comparable = [
            o for o in self._history if self._comparable(o.step_frequency_hz, step_frequency_hz)
        ]
        if len(comparable) <= self.window:
            return None  # need a reference trial before the window of worse ones
        tail = comparable[-self.window :]
        reference = comparable[: -self.window]
        best = min(reference, key=lambda o: o.rms_trend_deviation)
        threshold = (1.0 + self.growth_tolerance) * best.rms_trend_deviation
        threshold += self.absolute_tolerance
        if all(o.rms_trend_deviation > threshold for o in tail):
            return Divergence(
                reason=(
                    f"RMS(e_td) grew beyond {1.0 + self.growth_tolerance:.2f}x the best "
                    f"{best.rms_trend_deviation:.3e} m (iteration {best.iteration}) for "
                    f"{self.window} trial(s) near {step_frequency_hz:.3g} Hz: latest "
                    f"{rms_trend_deviation:.3e} m at iteration {iteration}"
                ),
                best_iteration=best.iteration,
                best_state_id=best.state_id,
            )
        return None
