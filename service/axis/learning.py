"""The axis's handle on the learning core: learner, current state, its tables.

Keeps the in-memory learned state consistent with the ledger: a state is adopted only
after the transaction that stored it committed (``adopt``), so memory never runs ahead
of what a restart would find.
"""

from __future__ import annotations

import numpy as np
import numpy.typing as npt

from piezo_ilc.service.api.models import TrialMetricsPayload
from piezo_ilc.service.learning import (
    Learner,
    LearningState,
    TrialMetrics,
    WaveformTables,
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
        self.learner = Learner(settings.to_config())
        self.state: LearningState = self.learner.initial_state()
        self.state_id: int | None = None
        self.tables: WaveformTables = self.learner.tables(self.state)
        self.limited = False

    @property
    def iteration(self) -> int:
        return int(self.state.iteration)

    @property
    def step_size(self) -> float:
        """kappa [m/rad] of the waveform design."""
        return float(self.learner.config.design.step_size)

    @property
    def config_json(self) -> str:
        return self.settings.model_dump_json()

    @property
    def theta(self) -> list[float]:
        return [float(v) for v in np.asarray(self.state.theta_u).ravel()]

    @property
    def basis_names(self) -> list[str]:
        """Basis family descriptions in theta order (e.g. ``fourier(100)``, ``slope``)."""
        return list(self.learner.basis)

    # -- adopting states --------------------------------------------------------------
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

    def decode(self, stored: StoredState) -> LearningState:
        try:
            return LearningState.from_json(stored.state_json, self.learner.config)
        except ValueError as exc:
            raise LedgerCorruptError(
                f"learned_states row {stored.id} of {stored.actuator} does not decode: {exc}"
            ) from exc

    def adopt(self, state: LearningState, state_id: int | None) -> None:
        tables = self.learner.tables(state)
        self.state, self.state_id, self.tables = state, state_id, tables

    def with_learning_gain(self, learning_gain: float) -> tuple[LearningSettings, Learner]:
        """Settings and a learner with a new gamma (ValueError when outside the bound).

        Building a learner precomputes its waveform terms (milliseconds): call it through
        ``asyncio.to_thread``, then ``use`` the result on the loop.
        """
        data = self.settings.model_dump()
        data["learning_gain"] = learning_gain
        settings = LearningSettings.model_validate(data)
        return settings, Learner(settings.to_config())

    def use(self, settings: LearningSettings, learner: Learner) -> None:
        self.settings, self.learner = settings, learner

    def metrics_only(
        self, alpha: npt.NDArray[np.float64], position: npt.NDArray[np.float64]
    ) -> TrialMetrics:
        """Metrics of a trial that is not learned from (the learner's error definition;
        pure numpy, safe in a worker thread)."""
        return trial_metrics(alpha, self.learner.error_of(alpha, position))
