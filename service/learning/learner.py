"""The Learner facade: one trial in, updated parameters and next trial's tables out.

Pure and thread-safe: a Learner holds only read-only precomputed arrays, so ``learn`` can
run in a worker thread while the caller keeps using the previous state.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import numpy.typing as npt

from piezo_ilc.service.learning.basis import BasisFamily, parameter_names, total_size
from piezo_ilc.service.learning.config import LearningConfig
from piezo_ilc.service.learning.design import WaveformDesign
from piezo_ilc.service.learning.errors import MalformedTrial
from piezo_ilc.service.learning.fit import FitResult, NormalEquations, bounded_fit_result
from piezo_ilc.service.learning.metrics import TrialMetrics, tracking_error, trial_metrics
from piezo_ilc.service.learning.solve import NoiseBlock, solve_bounded, table_moments
from piezo_ilc.service.learning.state import LearningState
from piezo_ilc.service.learning.tables import CHANNELS, WaveformTables, nominal_tables

FloatArray = npt.NDArray[np.float64]

LIMIT_TOLERANCE_V = 1e-9  # excess below this is float rounding: clipped, not reported


@dataclass(frozen=True)
class VoltageLimit:
    """A shear channel whose correction was scaled down to stay within the range."""

    channel: str
    requested_min_v: float
    requested_max_v: float
    scale: float


@dataclass(frozen=True)
class LearningOutcome:
    """Result of one ``Learner.learn``: new state, metrics of the trial learned from (before
    the update), tables for the next trial, and any limiting (empty tuple when none)."""

    state: LearningState
    metrics: TrialMetrics
    tables: WaveformTables
    limited: tuple[VoltageLimit, ...]
    theta_error: FloatArray
    fit: FitResult


def waveform_terms(
    families: tuple[BasisFamily, ...], alpha: FloatArray, design: WaveformDesign
) -> FloatArray:
    """Read-only table terms of every parameter, (2, L, m): what a unit θ adds to s1, s2."""
    terms = np.concatenate([f.waveform_terms(alpha, design) for f in families], axis=2)
    terms.flags.writeable = False
    return terms


def limited_tables(
    nominal: WaveformTables, terms: FloatArray, applied: npt.NDArray[np.bool_], theta: FloatArray
) -> tuple[FloatArray, WaveformTables, tuple[VoltageLimit, ...]]:
    """Tables for θ, scaling the applied correction down if it would leave the range.

    Returns the θ actually used (scaled where limited: anti-windup, so the stored state
    reproduces the emitted tables exactly), the tables and the limits applied.
    """
    correction = terms @ np.where(applied, theta, 0.0)  # (2, L): s1, s2 corrections [V]
    shears_nominal = nominal.volts[2:]
    requested = shears_nominal + correction
    v_max = nominal.voltage_max
    scale = 1.0
    if np.max(np.abs(requested)) > v_max + LIMIT_TOLERANCE_V:
        headroom = np.where(correction > 0.0, v_max - shears_nominal, -v_max - shears_nominal)
        with np.errstate(divide="ignore", invalid="ignore"):
            ratios = np.where(correction != 0.0, headroom / correction, np.inf)
        scale = float(max(0.0, min(1.0, float(np.min(ratios)))))
    limits: list[VoltageLimit] = []
    if scale < 1.0:
        for k in range(2):
            if np.max(np.abs(requested[k])) > v_max:
                limits.append(
                    VoltageLimit(
                        CHANNELS[2 + k],
                        float(requested[k].min()),
                        float(requested[k].max()),
                        scale,
                    )
                )
        theta = np.where(applied, theta * scale, theta)
        # rebuild from the stored θ so that tables(state) reproduces these exactly
        correction = terms @ np.where(applied, theta, 0.0)
    shears = np.clip(shears_nominal + correction, -v_max, v_max)  # clip: rounding only
    volts = np.concatenate([nominal.volts[:2], shears])
    tables = WaveformTables(volts, v_max, nominal.contact_threshold)
    return theta, tables, tuple(limits)


class Learner:
    """α-domain ILC with one table: θ_u ← Q·(θ_u + γ·θ_e), θ_e the least-squares fit of
    the trial's error and Q the diagonal robustness filter of the configuration
    (``forgetting``). The rate-aware learner (``RateAwareLearner``) keeps one such θ per
    step frequency; this one is the paper's method as published."""

    def __init__(self, config: LearningConfig) -> None:
        self.config = config
        self.families = tuple(config.basis_families())
        self.size = total_size(self.families)
        self.parameter_names = parameter_names(self.families)
        self.basis = tuple(f.description for f in self.families)
        self.nominal = nominal_tables(config.design, config.table_length)
        self._terms = waveform_terms(self.families, self.nominal.alpha, config.design)
        self._applied = np.concatenate(
            [np.full(f.size, f.applied, dtype=bool) for f in self.families]
        )
        self._noise_block = NoiseBlock(np.arange(self.size), table_moments(self._terms))
        # the slope: applied in full, never shrunk (solve_bounded's ``unshrunk``)
        self._slope_columns = np.flatnonzero(np.concatenate(
            [np.full(f.size, f.applied and not f.periodic, dtype=bool) for f in self.families]
        )).tolist()
        forgetting = config.forgetting_factors()
        forgetting.flags.writeable = False
        self.forgetting = forgetting  # diagonal of Q, θ order
        self._forgetting_record = tuple(float(q) for q in forgetting)

    def initial_state(self) -> LearningState:
        """Iteration 0, no correction: the nominal tables."""
        return LearningState(
            iteration=0,
            theta_u=np.zeros(self.size),
            basis=self.basis,
            forgetting=self._forgetting_record,
        )

    def error_of(self, alpha: npt.ArrayLike, position: npt.ArrayLike) -> FloatArray:
        """The tracking error [m] of one trial (:func:`tracking_error`: offset removed)."""
        return tracking_error(alpha, position, self.config.design.step_size)

    def fit(self, alpha: npt.ArrayLike, error: npt.ArrayLike) -> FitResult:
        """Least-squares reconstruction of ``error`` on the basis (streaming, checked), with
        the ridge that keeps the update's noise gain within ``noise_gain_limit``."""
        a = np.asarray(alpha, dtype=np.float64)
        if a.ndim != 1 or a.shape[0] == 0:
            raise MalformedTrial(f"alpha must be 1-D and non-empty, got shape {a.shape}")
        equations = NormalEquations(self.families, origin=float(a[0]))
        equations.add(a, error)
        equations.check()
        gram, rhs = equations.system()
        solution = solve_bounded(
            gram, rhs, [self._noise_block], self.config.gain_ratio,
            self.config.noise_gain_limit, refuse_ill_conditioned=True,
            names=self.parameter_names, nuisance=np.flatnonzero(~self._applied).tolist(),
            unshrunk=self._slope_columns,
        )
        return bounded_fit_result(
            solution, gram, rhs, equations.sum_squared_error, equations.sample_count
        )

    def reconstruct(self, alpha: npt.ArrayLike, error: npt.ArrayLike) -> FloatArray:
        """θ_e such that e(α) ≈ Φ(α)·θ_e (non-periodic terms measured from α₀)."""
        return self.fit(alpha, error).theta

    def _limited(
        self, theta: FloatArray
    ) -> tuple[FloatArray, WaveformTables, tuple[VoltageLimit, ...]]:
        """Tables for θ, scaling the applied correction down if it would leave the range."""
        return limited_tables(self.nominal, self._terms, self._applied, theta)

    def tables(self, state: LearningState) -> WaveformTables:
        """Waveform tables of a state (limited to the voltage range)."""
        state.check_matches(self.config)
        return self._limited(np.asarray(state.theta_u, dtype=np.float64))[1]

    def learn(
        self, state: LearningState, alpha: npt.ArrayLike, position: npt.ArrayLike
    ) -> LearningOutcome:
        """One ILC iteration from a trial (α unwrapped [rad], position [m]).

        Raises a specific LearningError, before any update, when the data cannot support
        the fit; ``state`` itself is never modified.
        """
        state.check_matches(self.config)
        a = np.asarray(alpha, dtype=np.float64)
        error = self.error_of(a, position)
        metrics = trial_metrics(a, error)
        fit = self.fit(a, error)
        step = self.config.learning_gain * fit.theta
        # Q outside the sum (u ← Q(u + L·e), the ILC Q-filter form): per trial a harmonic
        # contracts by q_i·(1 − γc), so 0 < γc < 2 still suffices for every 0 < q_i <= 1
        # (q·θ + γ·θ_e would need γc < 1 + q_i, eroding the margin for c ≠ ĉ).
        theta = self.forgetting * (state.theta_u + step)
        # estimated-only terms (the constant) are not integrated: they hold the latest
        # estimate, so a long campaign cannot wind them up
        theta = np.where(self._applied, theta, step)
        theta, tables, limits = self._limited(theta)
        new_state = LearningState(
            iteration=state.iteration + 1,
            theta_u=theta,
            basis=self.basis,
            forgetting=self._forgetting_record,
        )
        return LearningOutcome(new_state, metrics, tables, limits, fit.theta, fit)
