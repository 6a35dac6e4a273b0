"""The compensation methods compared by the experiments, behind one small interface.

Every method starts from the same nominal waveform tables and, trial after trial, is asked
for a :class:`Command` and then shown the :class:`TrialData` that came back:

- :class:`NoLearning`: the nominal waveforms, every trial.
- :class:`TimeDomainILC`: the textbook lifted P-type ILC indexed by sample number,
  ``u_{j+1}[k] = u_j[k] + γ·e_j[k]``, applied as an extra voltage on both shears at sample
  k: what one would do without the insight that the disturbance lives in α.
- :class:`BinnedCorrection`: a position-binned correction table as in motor anticogging:
  the error averaged per α bin, added to both shear tables with a gain.
- :class:`AlphaDomainILC`: the learning core's single-table learner
  (``service.learning.Learner``), with periodic radial basis functions (the 2020 variant,
  with or without the slope term) or Fourier harmonics plus the slope term (the 2023
  method), depending on the ``LearningConfig`` it is given.
- :class:`RateAwareILC`: the rate-aware learner (``service.learning.RateAwareLearner``):
  one table per knot frequency, blended by f_α on the board.
"""

from __future__ import annotations

import math
from typing import Protocol

import numpy as np

from piezo_ilc.service.experiments.errors import MethodConfigError
from piezo_ilc.service.experiments.trial import (
    SHEAR_CHANNELS,
    Command,
    FloatArray,
    KnotSet,
    TrialData,
)
from piezo_ilc.service.learning import (
    Learner,
    LearningConfig,
    RateAwareConfig,
    RateAwareLearner,
    RateAwareOutcome,
    tracking_error,
    trend_deviation,
)


class CompensationMethod(Protocol):
    """One way of choosing the actuator inputs of the next trial from the last one."""

    @property
    def name(self) -> str:
        """Short label used in CSV files and plots."""
        ...

    def command(self, sample_count: int) -> Command:
        """Inputs of the next trial, which will record ``sample_count`` samples."""
        ...

    def learn(self, trial: TrialData) -> None:
        """Take the samples of the trial just run into account for the next one."""
        ...


def _check_gain(learning_gain: float) -> None:
    if not (math.isfinite(learning_gain) and learning_gain > 0.0):
        raise MethodConfigError(f"learning gain must be finite and > 0, got {learning_gain}")


class NoLearning:
    """Nominal waveforms in every trial."""

    name = "nominal"

    def __init__(self, nominal_volts: FloatArray) -> None:
        self._tables = nominal_volts.copy()

    def command(self, sample_count: int) -> Command:
        return Command(self._tables)

    def learn(self, trial: TrialData) -> None:
        """Nothing to learn."""


class TimeDomainILC:
    """Lifted P-type ILC indexed by sample number (time), without the α insight.

    Parameters
    ----------
    nominal_volts : (4, L) tables used unchanged in every trial.
    gain_volts_per_metre : γ [V/m] of ``u_{j+1} = u_j + γ·e_j`` (γ = 1/ĉ for one-trial
        convergence when time and α are affinely related).
    step_size : κ [m/rad] of the reference κ·α.
    offset_limit_volts : bound on |u| (anti-windup: the amplifier saturates anyway).
    detrend : learn from the error minus its best straight line *in time* (the default).
        The raw error contains the slope mismatch, a ramp in time; learned as is, u ramps
        by tens of volts per trial, shifts the shears' hysteresis operating point and the
        loop diverges on the default actuator (see docs/experiments.md), so the fair
        baseline removes it, which needs no α knowledge at all.

    Notes
    -----
    The lifted system of a static-gain plant is ``e_{j+1} = (I − γ c I) e_j`` in sample
    index k, so it converges in time exactly as the α-domain law does in α *provided*
    sample k lands at the same α in every trial. When f_α changes between trials, the
    correction learned for sample k is applied at another angle and becomes a
    disturbance itself. A trial of another length is truncated or padded with zeros.
    """

    def __init__(
        self,
        nominal_volts: FloatArray,
        gain_volts_per_metre: float,
        step_size: float,
        offset_limit_volts: float,
        detrend: bool = True,
        name: str = "time-ILC",
    ) -> None:
        _check_gain(gain_volts_per_metre)
        self.name = name
        if not offset_limit_volts > 0.0:
            raise MethodConfigError(f"offset limit must be > 0, got {offset_limit_volts}")
        self._tables = nominal_volts.copy()
        self._gain = gain_volts_per_metre
        self._step_size = step_size
        self._limit = offset_limit_volts
        self._detrend = detrend
        self._offset: FloatArray = np.zeros(0)

    def _offset_for(self, sample_count: int) -> FloatArray:
        offset = np.zeros(sample_count)
        shared = min(sample_count, self._offset.shape[0])
        offset[:shared] = self._offset[:shared]
        return offset

    def command(self, sample_count: int) -> Command:
        return Command(self._tables, self._offset_for(sample_count))

    def learn(self, trial: TrialData) -> None:
        error = tracking_error(trial.alpha, trial.position, self._step_size)
        if self._detrend:
            error = trend_deviation(trial.t, error)
        offset = self._offset_for(trial.sample_count) + self._gain * error
        self._offset = np.clip(offset, -self._limit, self._limit)


class BinnedCorrection:
    """Position-binned correction table (motor anticogging practice), in α.

    Parameters
    ----------
    nominal_volts : (4, L) nominal tables.
    gain_volts_per_metre : gain [V/m] applied to the per-bin mean error.
    step_size : κ [m/rad].
    bin_count : number of equal α bins over one cycle.
    detrend : remove the best straight line of the error before binning. A periodic table
        cannot represent a slope (binning it would fold the ramp into a sawtooth whose jump
        moves the mover), so the fair baseline leaves the slope alone.

    Notes
    -----
    The per-bin mean is a local average: a bin with n samples keeps ``1/√n`` of the noise,
    a bin with no sample (non-equidistant, sparse sampling at high f_α) has no estimate at
    all and is filled by periodic linear interpolation from its neighbours, and structure
    narrower than a bin is averaged away. The table at the L waveform angles is the
    periodic linear interpolation of the bin centres.
    """

    name = "binned"

    def __init__(
        self,
        nominal_volts: FloatArray,
        gain_volts_per_metre: float,
        step_size: float,
        bin_count: int = 1024,
        detrend: bool = True,
    ) -> None:
        _check_gain(gain_volts_per_metre)
        if bin_count < 2:
            raise MethodConfigError(f"bin count must be >= 2, got {bin_count}")
        self._nominal = nominal_volts.copy()
        self._gain = gain_volts_per_metre
        self._step_size = step_size
        self._bin_count = bin_count
        self._detrend = detrend
        self._correction = np.zeros(bin_count)  # volts per bin
        self.empty_bins_last_trial = 0

    @property
    def correction_volts(self) -> FloatArray:
        """Current correction per bin [V] (a copy)."""
        return self._correction.copy()

    def command(self, sample_count: int) -> Command:
        length = self._nominal.shape[1]
        width = 2.0 * np.pi / self._bin_count
        centres = (np.arange(self._bin_count) + 0.5) * width
        table_angles = 2.0 * np.pi * np.arange(length) / length
        correction = np.interp(table_angles, centres, self._correction, period=2.0 * np.pi)
        tables = self._nominal.copy()
        for channel in SHEAR_CHANNELS:
            tables[channel] += correction
        return Command(tables)

    def learn(self, trial: TrialData) -> None:
        error = tracking_error(trial.alpha, trial.position, self._step_size)
        if self._detrend:
            error = trend_deviation(trial.alpha, error)
        width = 2.0 * np.pi / self._bin_count
        bins = np.minimum(
            (np.mod(trial.alpha, 2.0 * np.pi) / width).astype(np.int64), self._bin_count - 1
        )
        counts = np.bincount(bins, minlength=self._bin_count)
        sums = np.bincount(bins, weights=error, minlength=self._bin_count)
        filled = counts > 0
        self.empty_bins_last_trial = int(np.count_nonzero(~filled))
        centres = (np.arange(self._bin_count) + 0.5) * width
        means = np.interp(
            centres, centres[filled], sums[filled] / counts[filled], period=2.0 * np.pi
        )
        self._correction = self._correction + self._gain * means


class AlphaDomainILC:
    """α-domain ILC through the learning core (RBF or Fourier + slope basis).

    Parameters
    ----------
    name : label of the method.
    config : learning configuration (basis, gain, design).
    learn_trend_deviation : hand the learner the trendline deviation instead of the error
        (position rebuilt as ``κ·(α − α₀) − e_td``). For a basis without the slope term
        (the 2020 RBF variant): the least-squares projection of the slope ramp on periodic
        functions is a sawtooth, and applying it would make the mover jump once a cycle.
    """

    def __init__(
        self, name: str, config: LearningConfig, learn_trend_deviation: bool = False
    ) -> None:
        self._name = name
        self._step_size = config.design.step_size
        self._learn_trend_deviation = learn_trend_deviation
        self._learner = Learner(config)
        self._state = self._learner.initial_state()
        self._tables: FloatArray = self._learner.tables(self._state).volts.copy()
        self.limited_trials = 0

    @property
    def name(self) -> str:
        return self._name

    @property
    def tables_volts(self) -> FloatArray:
        """Tables of the next trial [V] (a copy)."""
        return self._tables.copy()

    def command(self, sample_count: int) -> Command:
        return Command(self._tables)

    def learn(self, trial: TrialData) -> None:
        position = trial.position
        if self._learn_trend_deviation:
            error = tracking_error(trial.alpha, trial.position, self._step_size)
            position = self._step_size * (trial.alpha - trial.alpha[0]) - trend_deviation(
                trial.alpha, error
            )
        outcome = self._learner.learn(self._state, trial.alpha, position)
        self._state = outcome.state
        self._tables = np.asarray(outcome.tables.volts, dtype=np.float64).copy()
        if outcome.limited:
            self.limited_trials += 1


class RateAwareILC:
    """The rate-aware learner: a table per knot frequency, the board blending them by f_α.

    It learns from the trial's time column, angle and position, as the daemon does; the
    command holds the knot sets of both directions (a direction without knots runs the
    other's when the configuration mirrors, else the nominal tables).
    """

    def __init__(self, name: str, config: RateAwareConfig) -> None:
        self._name = name
        self.learner = RateAwareLearner(config)
        self.state = self.learner.initial_state()
        self.outcomes: list[RateAwareOutcome] = []

    @property
    def name(self) -> str:
        return self._name

    def knot_set(self, direction: int) -> KnotSet:
        """What the board holds for one direction (one nominal knot when nothing is)."""
        source = [
            k for k in self.learner.knots(self.state)
            if (k.frequency_hz > 0.0) == (direction > 0)
        ]
        if not source and self.learner.config.mirror_direction:
            source = [
                k for k in self.learner.knots(self.state)
                if (k.frequency_hz > 0.0) != (direction > 0)
            ]
        if not source:
            nominal = np.asarray(self.learner.nominal.volts, dtype=np.float64)
            return KnotSet(np.array([1.0]), nominal[np.newaxis])
        source.sort(key=lambda k: abs(k.frequency_hz))
        return KnotSet(
            np.array([abs(k.frequency_hz) for k in source]),
            np.stack([np.asarray(k.tables.volts, dtype=np.float64) for k in source]),
        )

    def command(self, sample_count: int) -> Command:
        forward, backward = self.knot_set(1), self.knot_set(-1)
        return Command(forward.tables_volts[0], knots=(forward, backward))

    def learn(self, trial: TrialData) -> None:
        outcome = self.learner.learn(self.state, trial.t, trial.alpha, trial.position)
        self.state = outcome.state
        self.outcomes.append(outcome)
