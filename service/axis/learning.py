"""The axis's handle on the learning core: the rate-aware learner, the state it runs, and
the tables of that state the board must hold.

Keeps the in-memory learned state consistent with the ledger: a state is adopted only
after the transaction that stored it committed (``adopt``), so memory never runs ahead
of what a restart would find. A stored state of the single-table kind (ledgers of the
first release) is adopted as a one-knot rate-aware state, which is the same table at
every step frequency: exactly what the board ran before.
"""

from __future__ import annotations

import dataclasses
import math

import numpy as np
import numpy.typing as npt

from piezo_ilc.service.api.models import TrialMetricsPayload
from piezo_ilc.service.axis.banks import BoardTable, knots_for
from piezo_ilc.service.learning import (
    LearningState,
    RateAwareLearner,
    RateAwareState,
    SingleTableState,
    TrialMetrics,
    WaveformTables,
    migrate_single_table,
    tracking_error,
    trial_metrics,
)
from piezo_ilc.service.learning_config import LearningSettings
from piezo_ilc.service.ledger import LedgerCorruptError, NewState, StateSource, StoredState


def metrics_payload(metrics: TrialMetrics) -> TrialMetricsPayload:
    """The wire form of a trial's metrics."""
    return TrialMetricsPayload(
        rms_error_m=float(metrics.rms_error),
        rms_trend_deviation_m=float(metrics.rms_trend_deviation),
        slope=float(metrics.slope),
        max_abs_error_m=float(metrics.max_abs_error),
        sample_count=int(metrics.sample_count),
        alpha_coverage_rad=float(metrics.alpha_coverage),
    )


class LearningLink:
    """Learner + the state the axis currently runs."""

    def __init__(self, settings: LearningSettings) -> None:
        self.settings = settings
        self._scaled: tuple[LearningSettings, float, LearningSettings] | None = None
        self.learner = RateAwareLearner(settings.to_rate_aware_config())
        self.state: RateAwareState = self.learner.initial_state()
        self.state_id: int | None = None
        self.limited = False
        # a migrated single-table state: where its one knot sits until a trial says more
        self.migration_frequency_hz = 1.0

    @property
    def iteration(self) -> int:
        return int(self.state.iteration)

    @property
    def step_size(self) -> float:
        """kappa [m/rad] of the waveform design."""
        return float(self.learner.config.learning.design.step_size)

    @property
    def config_json(self) -> str:
        return self.settings.model_dump_json()

    @property
    def basis_names(self) -> list[str]:
        """Basis family descriptions in theta order (e.g. ``fourier(100)``, ``slope``)."""
        return list(self.state.basis)

    @property
    def knot_frequencies_hz(self) -> list[float]:
        return [k.frequency_hz for k in self.state.knots]

    def theta_at(self, step_frequency_hz: float) -> list[float]:
        """θ the board runs at a step frequency (the blend of the knots)."""
        theta = self.learner.theta_at(self.state, [step_frequency_hz])[0]
        return [float(v) for v in np.asarray(theta).ravel()]

    # -- what the board must hold --------------------------------------------------------
    def tables_at(self, step_frequency_hz: float) -> WaveformTables:
        return self.learner.tables_at(self.state, step_frequency_hz)

    def board_pair(
        self, step_frequency_hz: float, state: RateAwareState | None = None
    ) -> tuple[BoardTable, BoardTable]:
        """The two tables the board blends at ``step_frequency_hz`` for ``state`` (default
        the current one): the knots around |f| in the direction of f, or the nominal
        tables (no knot) where that direction has none."""
        direction = 1 if step_frequency_hz > 0.0 else -1
        knots = self.learner.direction_knots(self.state if state is None else state, direction)
        tables = [BoardTable(k.tables, abs(k.frequency_hz)) for k in knots]
        pair = knots_for(tables, step_frequency_hz)
        if pair is None:
            nominal = BoardTable(self.learner.nominal, None)
            return nominal, nominal
        return pair

    def knot_span(
        self, low_hz: float, high_hz: float, state: RateAwareState | None = None
    ) -> int:
        """How many distinct tables the board needs to follow f from ``low_hz`` to
        ``high_hz`` (same sign) with the model: the knots within, and the two around."""
        pairs = {self.board_pair(f, state) for f in (low_hz, high_hz)}
        inside = {
            k.frequency_hz for k in (state or self.state).knots
            if min(low_hz, high_hz) < k.frequency_hz < max(low_hz, high_hz)
        }
        ends = {t.content for pair in pairs for t in pair}
        return len(ends) + len(inside)

    # -- adopting states -----------------------------------------------------------------
    def initial_new_state(self) -> NewState:
        state = self.learner.initial_state()
        return NewState(
            state.iteration, state.to_json(), self.config_json, source=StateSource.INITIAL
        )

    def adopt_initial(self, state_id: int) -> None:
        self.adopt(self.learner.initial_state(), state_id)

    def adopt_stored(self, stored: StoredState) -> None:
        """Adopt a ledger row (raises LedgerCorruptError when it does not decode)."""
        self.adopt(self.decode(stored), stored.id)

    def decode(self, stored: StoredState) -> RateAwareState:
        try:
            return RateAwareState.from_json(stored.state_json, self.learner.config)
        except SingleTableState:
            return self._migrated(stored)
        except ValueError as exc:
            raise LedgerCorruptError(
                f"learned_states row {stored.id} of {stored.actuator} does not decode: {exc}"
            ) from exc

    def _migrated(self, stored: StoredState) -> RateAwareState:
        try:
            single = LearningState.from_json(stored.state_json, self.learner.config.learning)
            migrated = migrate_single_table(
                single, self.migration_frequency_hz, self.learner.config
            )
        except ValueError as exc:
            raise LedgerCorruptError(
                f"learned_states row {stored.id} of {stored.actuator} (a single-table state) "
                f"does not fit the configured learning settings: {exc}"
            ) from exc
        return dataclasses.replace(migrated, iteration=single.iteration)

    def adopt(self, state: RateAwareState, state_id: int | None) -> None:
        state.check_matches(self.learner.config)
        self.state, self.state_id = state, state_id

    def with_learning_gain(
        self, learning_gain: float
    ) -> tuple[LearningSettings, RateAwareLearner]:
        """Settings and a learner with a new gamma (ValueError when outside the bound).

        Building a learner precomputes its waveform terms (milliseconds): call it through
        ``asyncio.to_thread``, then ``use`` the result on the loop.
        """
        settings = self._settings_with_gain(learning_gain)
        return settings, RateAwareLearner(settings.to_rate_aware_config())

    def _settings_with_gain(self, learning_gain: float) -> LearningSettings:
        """The settings with γ = ``learning_gain``, validated (ValueError outside the bound)."""
        data = self.settings.model_dump()
        data["learning_gain"] = learning_gain
        return LearningSettings.model_validate(data)

    def scaled_gain(self, fraction: float) -> LearningSettings:
        """The settings with ``fraction`` of γ: an operation window's update.

        Windows of normal use are short, at whatever f_α the moves need, and the axis is
        positioning meanwhile: a smaller step averages their noise over more windows.
        Measured on the drifting minute (tests/daemon/test_operation_acceptance.py): at
        the campaign's γĉ = 1 a move faulted on its following error (1.06-1.28 µm over
        the 1 µm limit); at half of it the windows held 1.02x their noise floor.
        """
        if fraction == 1.0:
            return self.settings
        cached = self._scaled
        if cached is not None and cached[0] is self.settings and cached[1] == fraction:
            return cached[2]
        # validated once per settings
        scaled = self._settings_with_gain(fraction * self.settings.effective_learning_gain)
        self._scaled = (self.settings, fraction, scaled)
        return scaled

    def use(self, settings: LearningSettings, learner: RateAwareLearner) -> None:
        self.settings, self.learner = settings, learner

    def minimum_trial_cycles(self, step_frequency_hz: float, sample_rate_hz: float) -> int:
        """The fewest whole cycles an update may be learned from at this f and rate."""
        if not math.isfinite(step_frequency_hz) or step_frequency_hz == 0.0:
            raise ValueError(f"step frequency must be finite and non-zero: {step_frequency_hz}")
        return self.learner.minimum_trial_cycles(step_frequency_hz, sample_rate_hz)

    def metrics_only(
        self, alpha: npt.NDArray[np.float64], position: npt.NDArray[np.float64]
    ) -> TrialMetrics:
        """Metrics of a trial that is not learned from (the one definition of the error;
        pure numpy, safe in a worker thread)."""
        return trial_metrics(alpha, tracking_error(alpha, position, self.step_size))
