"""The rate-aware learner: one trial at any f_α profile in, every knot it excites updated.

Facade for the daemon and the CLI (docs/learning.md, "Rate-aware learning"):

- ``RateAwareLearner(config)``; ``initial_state()``;
- ``learn(state, time_s, alpha, position)`` → :class:`RateAwareOutcome` (raises a
  ``LearningError`` subclass before any change);
- ``knots(state)`` → the knot frequencies with their tables (what the board holds),
  ``tables_at(state, f_hz)`` → the tables the board runs at a constant f;
- :func:`minimum_trial_cycles` for validating a trial length.

Pure and thread-safe like ``Learner``: only read-only precomputed arrays are held.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import NoReturn

import numpy as np
import numpy.typing as npt

from piezo_ilc.service.learning.basis import parameter_names
from piezo_ilc.service.learning.errors import (
    IncompleteCycleCoverage,
    TooFewSamples,
)
from piezo_ilc.service.learning.fit import FitResult, NormalEquations, bounded_fit_result
from piezo_ilc.service.learning.knot_fit import KnotNormalEquations, slope_regressors
from piezo_ilc.service.learning.knots import knot_weights
from piezo_ilc.service.learning.learner import (
    VoltageLimit,
    limited_tables,
    waveform_terms,
)
from piezo_ilc.service.learning.metrics import TrialMetrics, tracking_error, trial_metrics
from piezo_ilc.service.learning.placement import KnotPlan, plan_knots
from piezo_ilc.service.learning.rate_model import Knot, RateAwareConfig, RateAwareState
from piezo_ilc.service.learning.samples import TrialSamples, trial_samples
from piezo_ilc.service.learning.solve import NoiseBlock, solve_bounded, table_moments
from piezo_ilc.service.learning.tables import WaveformTables, nominal_tables

FloatArray = npt.NDArray[np.float64]


@dataclass(frozen=True)
class KnotTables:
    """A knot the board holds: its step frequency [Hz] (negative: backwards) and tables."""

    frequency_hz: float
    tables: WaveformTables


@dataclass(frozen=True)
class FrequencyMetrics:
    """Metrics of the samples of one knot (their own offset and line removed)."""

    frequency_hz: float  # median step frequency of the samples, signed [Hz]
    knot_hz: float  # the knot they belong to, signed [Hz]
    metrics: TrialMetrics


@dataclass(frozen=True)
class KnotUpdate:
    """What the trial did to one knot of its direction.

    ``reason`` says why a knot was not updated, or why its update was shrunk; '' for a
    full update. ``noise_gain`` is the predicted RMS position noise the update adds per
    unit of measurement noise (nan when not updated), ``least_squares_noise_gain`` the
    same for the plain least-squares update.
    """

    frequency_hz: float
    created: bool
    updated: bool
    samples: float
    coverage_cycles: float
    noise_gain: float
    least_squares_noise_gain: float
    reason: str


@dataclass(frozen=True)
class KnotVoltageLimit:
    """A knot whose correction was scaled down to stay within the voltage range."""

    frequency_hz: float
    limit: VoltageLimit


@dataclass(frozen=True)
class RateAwareOutcome:
    """Result of one ``RateAwareLearner.learn``.

    ``metrics`` and ``frequency_metrics`` are of the trial learned from (before the
    update); ``knots`` reports every knot of the trial's direction; ``notes`` says in
    words what was refused, shrunk, dropped or excluded, and why.
    """

    state: RateAwareState
    metrics: TrialMetrics
    frequency_metrics: tuple[FrequencyMetrics, ...]
    knots: tuple[KnotUpdate, ...]
    limited: tuple[KnotVoltageLimit, ...]
    fit: FitResult
    direction: int
    sample_rate_hz: float
    used_samples: int
    notes: tuple[str, ...]


def minimum_trial_cycles(
    config: RateAwareConfig, f_alpha_hz: float, sample_rate_hz: float
) -> int:
    """Fewest whole cycles a constant-f_α trial needs for the learner to update from it.

    A knot needs ``min_samples_per_parameter`` × (its parameters) samples and, with a
    periodic basis, one whole cycle. E.g. the defaults (201 parameters, 4 per parameter)
    at 21 Hz with 1 kHz telemetry: 804 samples at 47.6 per cycle, 17 cycles.
    """
    if not (math.isfinite(f_alpha_hz) and f_alpha_hz != 0.0):
        raise ValueError(f"f_alpha must be finite and non-zero, got {f_alpha_hz!r}")
    if not (math.isfinite(sample_rate_hz) and sample_rate_hz > 0.0):
        raise ValueError(f"sample rate must be finite and > 0, got {sample_rate_hz!r}")
    required = required_support(config)
    per_cycle = sample_rate_hz / abs(f_alpha_hz)
    return max(1, math.ceil(required / per_cycle - 1e-9))


def required_support(config: RateAwareConfig) -> float:
    """Effective samples a knot needs before it is updated."""
    size = sum(f.size for f in config.knot_families())
    return math.ceil(config.learning.min_samples_per_parameter * size)


class RateAwareLearner:
    """Learns θ at knot frequencies (module docstring; docs/learning.md)."""

    def __init__(self, config: RateAwareConfig) -> None:
        self.config = config
        self.learning = config.learning
        self.families = tuple(config.knot_families())
        self.size = sum(f.size for f in self.families)  # parameters per knot
        self.parameter_names = parameter_names(self.families)
        self.basis = tuple(f.description for f in self.families)
        self.nominal = nominal_tables(self.learning.design, self.learning.table_length)
        self._terms = waveform_terms(self.families, self.nominal.alpha, self.learning.design)
        self._applied = np.ones(self.size, dtype=bool)
        self._moments = table_moments(self._terms)
        self._moments.flags.writeable = False
        forgetting = config.knot_forgetting()
        forgetting.flags.writeable = False
        self.forgetting = forgetting
        self._forgetting_record = tuple(float(q) for q in forgetting)
        self._periodic = any(f.periodic for f in self.families)
        self._slope = any(not f.periodic for f in self.families)

    # -- model -------------------------------------------------------------------------
    def initial_state(self) -> RateAwareState:
        """No knots: the nominal tables at every step frequency."""
        return RateAwareState(0, self.basis, self._forgetting_record, ())

    def _source(self, state: RateAwareState, direction: int) -> tuple[Knot, ...]:
        """The knots the board runs in ``direction``: its own, or (mirror) the other's."""
        own = state.direction_knots(direction)
        if own or not self.config.mirror_direction:
            return own
        return state.direction_knots(-direction)

    def theta_at(self, state: RateAwareState, f_hz: npt.ArrayLike) -> FloatArray:
        """θ the board runs at each step frequency, (N, m): the blend of the knots."""
        f = np.atleast_1d(np.asarray(f_hz, dtype=np.float64))
        result = np.zeros((f.shape[0], self.size))
        for direction in (1, -1):
            rows = np.flatnonzero((f > 0.0) if direction > 0 else (f <= 0.0))
            source = self._source(state, direction)
            if rows.size and source:
                weights = knot_weights([abs(k.frequency_hz) for k in source], f[rows])
                result[rows] = weights @ np.stack([k.theta_u for k in source])
        return result

    def _tables(self, theta: FloatArray) -> WaveformTables:
        return limited_tables(self.nominal, self._terms, self._applied, theta)[1]

    def direction_knots(self, state: RateAwareState, direction: int) -> tuple[KnotTables, ...]:
        """The knots the board blends between while walking in ``direction`` (+1 or -1):
        that direction's own, or the other's when it has none and ``mirror_direction``
        is set; empty: the nominal tables."""
        state.check_matches(self.config)
        return tuple(
            KnotTables(k.frequency_hz, self._tables(k.theta_u))
            for k in self._source(state, 1 if direction > 0 else -1)
        )

    def knots(self, state: RateAwareState) -> tuple[KnotTables, ...]:
        """Every knot with its tables, by signed frequency: what the board must hold."""
        state.check_matches(self.config)
        return tuple(KnotTables(k.frequency_hz, self._tables(k.theta_u)) for k in state.knots)

    def tables_at(self, state: RateAwareState, f_hz: float) -> WaveformTables:
        """The tables the board runs at a constant step frequency ``f_hz`` (the blend rule
        of ``knots.knot_weights`` applied to the knots' tables; nominal without knots)."""
        state.check_matches(self.config)
        if not math.isfinite(f_hz):
            raise ValueError(f"f_alpha must be finite, got {f_hz!r}")
        source = self._source(state, 1 if f_hz > 0.0 else -1)
        if not source:
            return self.nominal
        weights = knot_weights([abs(k.frequency_hz) for k in source], [f_hz])[0]
        volts = sum(
            (w * self._tables(k.theta_u).volts for w, k in zip(weights, source, strict=True)
             if w > 0.0),
            np.zeros_like(self.nominal.volts),
        )
        v_max = self.nominal.voltage_max
        return WaveformTables(
            np.clip(volts, -v_max, v_max), v_max, self.nominal.contact_threshold
        )

    def minimum_trial_cycles(self, f_alpha_hz: float, sample_rate_hz: float) -> int:
        """:func:`minimum_trial_cycles` of this learner's configuration."""
        return minimum_trial_cycles(self.config, f_alpha_hz, sample_rate_hz)

    # -- learning ----------------------------------------------------------------------
    def learn(
        self,
        state: RateAwareState,
        time_s: npt.ArrayLike,
        alpha: npt.ArrayLike,
        position: npt.ArrayLike,
    ) -> RateAwareOutcome:
        """One update from a trial (time [s], unwrapped α [rad], position [m]).

        Raises a specific ``LearningError`` before any change when the recording is
        malformed (``samples.trial_samples``) or no knot can be updated from it
        (``TooFewSamples``, ``IncompleteCycleCoverage``); ``state`` is never modified.
        """
        state.check_matches(self.config)
        samples = trial_samples(time_s, alpha, position, self.learning.design.step_size)
        error = tracking_error(samples.alpha, samples.position, self.learning.design.step_size)
        metrics = trial_metrics(samples.alpha, error)
        direction = samples.direction
        own = state.direction_knots(direction)
        plan = plan_knots(
            [abs(k.frequency_hz) for k in own],
            np.abs(samples.step_frequency_hz),
            samples.alpha,
            log_tolerance=self.config.log_tolerance,
            log_spacing=self.config.log_spacing,
            max_knots=self.config.max_knots,
            required_support=required_support(self.config),
            periodic=self._periodic,
        )
        fitted = np.flatnonzero(plan.fitted)
        if fitted.size == 0 or not np.any(plan.used):
            self._refuse(plan, direction)
        base = self.theta_at(state, direction * plan.frequencies_hz)
        for j, f in enumerate(plan.frequencies_hz):
            match = [k for k in own if abs(k.frequency_hz) == f]
            if match:
                base[j] = match[0].theta_u  # exactly what the knot holds
        fit, block_gains = self._fit(samples, error, plan, fitted)
        gain = self.learning.learning_gain
        new_knots = list(state.direction_knots(-direction))
        limits: list[KnotVoltageLimit] = []
        reports: list[KnotUpdate] = []
        updates = {abs(k.frequency_hz): k.updates for k in own}
        for j, f in enumerate(plan.frequencies_hz):
            signed = float(direction * f)
            if not plan.fitted[j]:
                new_knots.append(next(k for k in own if abs(k.frequency_hz) == f))
                reports.append(
                    KnotUpdate(signed, False, False, float(plan.support[j]),
                               float(plan.coverage_cycles[j]), math.nan, math.nan,
                               f"not updated: {plan.reasons[j]}")
                )
                continue
            index = int(np.flatnonzero(fitted == j)[0])
            step = gain * fit.theta[index * self.size : (index + 1) * self.size]
            theta = self.forgetting * (base[j] + step)
            theta, _, knot_limits = limited_tables(
                self.nominal, self._terms, self._applied, theta
            )
            limits.extend(KnotVoltageLimit(signed, limit) for limit in knot_limits)
            new_knots.append(Knot(signed, theta, updates.get(float(f), 0) + 1))
            noise, plain = block_gains[index]
            reason = ""
            if fit.ridge > 0.0:
                reason = (
                    f"shrunk: the least-squares update would add {plain:.3g}x the "
                    f"measurement noise (limit {self.learning.noise_gain_limit:g}x), a ridge "
                    f"keeps it at {noise:.3g}x"
                )
            reports.append(
                KnotUpdate(signed, bool(plan.new[j]), True, float(plan.support[j]),
                           float(plan.coverage_cycles[j]), noise, plain, reason)
            )
        new_state = RateAwareState(
            iteration=state.iteration + 1,
            basis=self.basis,
            forgetting=self._forgetting_record,
            knots=tuple(new_knots),
        )
        notes = [  # as in _refuse: knots the trial did not touch at all are not news
            f"{r.frequency_hz:.4g} Hz: {r.reason}"
            for r in reports
            if r.reason and (r.updated or r.samples > 0.0)
        ]
        notes += list(plan.dropped)
        excluded = int(samples.sample_count - np.count_nonzero(plan.used))
        if excluded:
            notes.append(
                f"{excluded} of {samples.sample_count} samples not used (between step "
                "frequencies, or at knots that were not updated)"
            )
        return RateAwareOutcome(
            state=new_state,
            metrics=metrics,
            frequency_metrics=self._frequency_metrics(samples, plan, direction),
            knots=tuple(reports),
            limited=tuple(limits),
            fit=fit,
            direction=direction,
            sample_rate_hz=samples.sample_rate_hz,
            used_samples=int(np.count_nonzero(plan.used)),
            notes=tuple(n for n in notes if n),
        )

    def _refuse(self, plan: KnotPlan, direction: int) -> NoReturn:
        """Raise why no knot can be updated (coverage only: IncompleteCycleCoverage)."""
        lines = [  # knots the trial did not touch at all are not news
            f"{direction * f:.4g} Hz: {reason}"
            for f, reason, support in zip(
                plan.frequencies_hz, plan.reasons, plan.support, strict=True
            )
            if reason and support > 0.0
        ]
        lines += list(plan.dropped)
        detail = "; ".join(lines) if lines else "no sample could be used"
        if lines and all("cycle" in line for line in lines):
            raise IncompleteCycleCoverage(f"no knot can be updated from this trial: {detail}")
        raise TooFewSamples(
            f"no knot can be updated from this trial: {detail} (minimum_trial_cycles gives "
            "the trial length a step frequency needs)"
        )

    def _fit(
        self,
        samples: TrialSamples,
        error: FloatArray,
        plan: KnotPlan,
        fitted: npt.NDArray[np.int64],
    ) -> tuple[FitResult, list[tuple[float, float]]]:
        """θ_e of the fitted knots (m per knot, then the constant) with bounded noise, and
        each knot's noise gain (after the ridge, least squares)."""
        used = plan.used
        alpha = samples.alpha
        weights = plan.weights[:, fitted]
        constant = self.learning.constant
        equations: NormalEquations | KnotNormalEquations
        if fitted.size == 1 and np.all(weights == 1.0):
            # one knot, every sample on it: the single-table equations (slope = α − α₀)
            families = list(self.learning.basis_families())  # Fourier…, slope, constant
            single = NormalEquations(families, origin=float(alpha[0]))
            single.add(alpha, error)
            single.check()
            equations = single
        else:
            regressors = (
                slope_regressors(alpha, weights, self.learning.design) if self._slope else None
            )
            knots = KnotNormalEquations(self.families, fitted.size, constant)
            knots.add(
                alpha[used], error[used], weights[used],
                None if regressors is None else regressors[used],
            )
            equations = knots
        gram, rhs = equations.system()
        blocks = [
            NoiseBlock(np.arange(i * self.size, (i + 1) * self.size), self._moments)
            for i in range(fitted.size)
        ]
        names = [
            f"{name}@{plan.frequencies_hz[j]:g}Hz" for j in fitted for name in self.parameter_names
        ] + (["constant"] if constant else [])
        solution = solve_bounded(
            gram, rhs, blocks, self.learning.gain_ratio, self.learning.noise_gain_limit,
            refuse_ill_conditioned=False, names=names,
            nuisance=[gram.shape[0] - 1] if constant else [],
            unshrunk=self._slope_columns(fitted.size),
        )
        gains = list(zip(solution.noise_gains, solution.least_squares_noise_gains, strict=True))
        fit = bounded_fit_result(
            solution, gram, rhs, equations.sum_squared_error, equations.sample_count
        )
        return fit, gains

    def _slope_columns(self, knot_count: int) -> list[int]:
        """θ columns of every fitted knot's non-periodic (slope) terms: applied in full,
        never shrunk (``solve.solve_bounded``'s ``unshrunk``)."""
        offsets = np.cumsum([0] + [f.size for f in self.families])
        local = [
            int(c)
            for f, start in zip(self.families, offsets[:-1], strict=True) if not f.periodic
            for c in range(int(start), int(start) + f.size)
        ]
        return [j * self.size + c for j in range(knot_count) for c in local]

    def _frequency_metrics(
        self, samples: TrialSamples, plan: KnotPlan, direction: int
    ) -> tuple[FrequencyMetrics, ...]:
        """Metrics per knot of the samples that belong to it most."""
        owner = np.argmax(plan.weights, axis=1)
        found = []
        for j, f in enumerate(plan.frequencies_hz):
            rows = np.flatnonzero(owner == j)
            if rows.size < 2 or samples.alpha[rows[-1]] == samples.alpha[rows[0]]:
                continue
            error = tracking_error(
                samples.alpha[rows], samples.position[rows], self.learning.design.step_size
            )
            found.append(
                FrequencyMetrics(
                    float(np.median(samples.step_frequency_hz[rows])),
                    float(direction * f),
                    trial_metrics(samples.alpha[rows], error),
                )
            )
        return tuple(found)
