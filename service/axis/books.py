"""The axis's books: after a trial, learn (off the loop), judge, commit once, adopt, tell.

``close_trial`` is the I/O around the pure verdict (``service.axis.verdict``): the update
is computed in the learning worker, the verdict is committed in one ledger transaction,
and memory adopts the state by the row id the commit returned, so memory never runs
ahead of what a restart would find.
"""

from __future__ import annotations

import asyncio
import logging
import math
import time
from dataclasses import dataclass

from piezo_ilc.service.api.models import TrialMetricsPayload, TrialPayload, WaveformPayload
from piezo_ilc.service.axis.campaign import TrialPlan
from piezo_ilc.service.axis.divergence import DivergenceGuard
from piezo_ilc.service.axis.learning import LearningLink, metrics_payload
from piezo_ilc.service.axis.verdict import (
    LearnedUpdate,
    TrialLimits,
    Verdict,
    WindowCounts,
    judge,
    screen,
)
from piezo_ilc.service.axis.window import TrialData
from piezo_ilc.service.config import ActuatorConfig
from piezo_ilc.service.learning import LearningError, LearningState
from piezo_ilc.service.learning_worker import LearningWorker
from piezo_ilc.service.ledger import (
    CampaignRecord,
    CommittedTrial,
    Ledger,
    NewState,
    RawSamples,
    TrialEntry,
    TrialRow,
    TrialVerdict,
)
from piezo_ilc.service.observer import DaemonObserver

log = logging.getLogger(__name__)


@dataclass(frozen=True)
class ClosedTrial:
    """A committed trial: its verdict, metrics and row ids."""

    verdict: Verdict
    metrics: TrialMetricsPayload | None
    committed: CommittedTrial


class TrialBooks:
    """Learning, verdict and ledger records of one axis."""

    def __init__(
        self,
        config: ActuatorConfig,
        ledger: Ledger,
        observer: DaemonObserver,
        learning: LearningLink,
        worker: LearningWorker,
    ) -> None:
        self.config = config
        self.limits = TrialLimits(config.max_loss_fraction, config.min_alpha_coverage_cycles)
        self._ledger = ledger
        self._observer = observer
        self._learning = learning
        self._worker = worker
        self.table_crc: int | None = None  # the tables the board runs, as last confirmed

    async def _learn(self, data: TrialData) -> tuple[LearnedUpdate | None, str | None,
                                                    TrialMetricsPayload | None]:
        """The learning core's update (or its refusal) and the trial's metrics."""
        learning = self._learning
        position = data.position(self.config.metres_per_count)
        try:
            outcome = await self._worker.learn(
                learning.settings, learning.state, data.alpha, position
            )
        except LearningError as exc:
            return None, f"refused by the learning core: {type(exc).__name__}: {exc}", None
        state = LearningState.from_json(outcome.state_json)
        update = LearnedUpdate(state.iteration, outcome.state_json, outcome.limited, state)
        return update, None, metrics_payload(outcome.metrics)

    async def _metrics_only(self, data: TrialData) -> TrialMetricsPayload | None:
        if data.samples_received < 2:
            return None
        position = data.position(self.config.metres_per_count)
        try:
            metrics = await asyncio.to_thread(self._learning.metrics_only, data.alpha, position)
        except (LearningError, ValueError, FloatingPointError):
            return None  # too little data even for metrics; the reason says why
        return metrics_payload(metrics)

    async def close_trial(
        self,
        campaign: CampaignRecord,
        plan: TrialPlan,
        data: TrialData,
        guard: DivergenceGuard,
        started_unix_s: float,
    ) -> ClosedTrial:
        """Learn from ``data``, judge, commit the trial once, adopt, publish."""
        learning = self._learning
        counts = WindowCounts(
            data.samples_received,
            data.samples_lost,
            float(data.alpha[-1] - data.alpha[0]) if data.samples_received else 0.0,
        )
        refusal = screen(counts, self.limits)
        update: LearnedUpdate | None = None
        metrics: TrialMetricsPayload | None = None
        if refusal is None:
            update, refusal, metrics = await self._learn(data)
        if metrics is None:
            metrics = await self._metrics_only(data)
        ran_iteration, ran_state_id = learning.iteration, learning.state_id
        tripped = None
        if metrics is not None and self.config.divergence.enabled:
            tripped = guard.observe(
                ran_iteration, plan.profile.mean_hz, metrics.rms_trend_deviation_m, ran_state_id
            )
        verdict = judge(refusal, update, tripped)

        entry = TrialEntry(
            campaign_id=campaign.id,
            actuator=self.config.name,
            trial_index=plan.index,
            iteration=ran_iteration,
            ran_state_id=ran_state_id,
            table_crc32=self.table_crc,
            profile=plan.profile.describe(),
            profile_json=plan.profile.to_json(),
            mean_step_frequency_hz=plan.profile.mean_hz,
            samples_received=data.samples_received,
            samples_lost=data.samples_lost,
            metrics=metrics,
            verdict=verdict.kind,
            reason=verdict.reason,
            started_unix_s=started_unix_s,
            finished_unix_s=time.time(),
        )
        new_state = (
            None
            if verdict.update is None
            else NewState(verdict.update.iteration, verdict.update.state_json,
                          learning.config_json)
        )
        committed = await asyncio.to_thread(
            self._ledger.record_trial,
            entry,
            new_state,
            RawSamples(data.time_s, data.alpha, data.counts),
            plan.index + 1 >= campaign.trial_count,
            verdict.revert_to_state_id,
        )
        await self._adopt(verdict, committed)
        self._publish(entry, verdict)
        return ClosedTrial(verdict, metrics, committed)

    async def _adopt(self, verdict: Verdict, committed: CommittedTrial) -> None:
        """Committed: only now does memory follow the ledger, by the row id it returned."""
        if committed.state_id is None:
            return
        if verdict.update is not None:
            self._learning.adopt(verdict.update.state, committed.state_id)
            self._learning.limited = verdict.update.limited
            return
        stored = await asyncio.to_thread(self._ledger.state, committed.state_id)
        if stored is None:  # the row was committed a moment ago
            raise RuntimeError(f"learned_states row {committed.state_id} vanished")
        self._learning.adopt_stored(stored)

    def _publish(self, entry: TrialEntry, verdict: Verdict) -> None:
        metrics = entry.metrics
        self._observer.on_trial(
            TrialPayload(
                actuator=entry.actuator,
                campaign_id=entry.campaign_id,
                trial_index=entry.trial_index,
                iteration=entry.iteration,
                profile=entry.profile,
                mean_step_frequency_hz=entry.mean_step_frequency_hz,
                samples_received=entry.samples_received,
                samples_lost=entry.samples_lost,
                metrics=metrics,
                update_applied=entry.update_applied,
                reason=entry.reason,
                time_unix_s=entry.finished_unix_s,
            )
        )
        log.info(
            "trial recorded",
            extra={
                "axis": entry.actuator,
                "trial": entry.trial_index,
                "iteration": entry.iteration,
                "verdict": verdict.kind.value,
                "rms_td_m": None if metrics is None else metrics.rms_trend_deviation_m,
                "lost": entry.samples_lost,
                "reason": entry.reason,
            },
        )

    async def record_tables(self, crc: int, bank: int) -> None:
        """Record a table set the board accepted and runs; publish the waveform."""
        learning = self._learning
        self.table_crc = crc
        await asyncio.to_thread(
            self._ledger.record_table_set,
            self.config.name,
            learning.state_id,
            crc,
            learning.tables.length,
            bank,
            learning.limited,
        )
        self._observer.on_waveform(
            WaveformPayload(
                actuator=self.config.name,
                iteration=learning.iteration,
                table_crc32=crc,
                table_length=learning.tables.length,
                bank=bank,
                theta=learning.theta,
                basis=learning.basis_names,
                limited=learning.limited,
            )
        )


def replay_guard(guard: DivergenceGuard, rows: list[TrialRow]) -> None:
    """Rebuild the guard's memory from a campaign's committed trials (after a restart):
    every trial with metrics is observed again; a revert starts the memory afresh."""
    guard.reset()
    for row in rows:
        if row.metrics is not None:
            rms = row.metrics.rms_trend_deviation_m
            if math.isfinite(rms) and row.mean_step_frequency_hz > 0.0:
                guard.observe(row.iteration, row.mean_step_frequency_hz, rms, row.ran_state_id)
        if row.verdict is TrialVerdict.REVERTED:
            guard.reset()
