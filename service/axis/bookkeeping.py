"""After a trial: decide whether to learn, learn off the loop, commit, tell observers.

A trial is refused (recorded, not learned from) when too many samples were lost or it
covers too little alpha; the learning core may refuse too (``LearningError``), and its
reason is recorded. A divergence trip discards the update and reverts to the best state
in the same transaction as the trial.
"""

from __future__ import annotations

import asyncio
import json
import logging
import math
import time
from dataclasses import dataclass
from typing import Any

from piezo_ilc.service.api.models import TrialMetricsPayload, TrialPayload, WaveformPayload
from piezo_ilc.service.axis.campaign import TrialPlan
from piezo_ilc.service.axis.divergence import DivergenceGuard
from piezo_ilc.service.axis.learning import LearningLink, metrics_payload
from piezo_ilc.service.axis.window import TWO_PI, TrialData
from piezo_ilc.service.config import ActuatorConfig
from piezo_ilc.service.learning import LearningError, LearningState
from piezo_ilc.service.learning_worker import LearningWorker, WorkerOutcome
from piezo_ilc.service.ledger import CampaignRecord, Ledger, NewState, RawSamples, TrialEntry
from piezo_ilc.service.observer import DaemonObserver

log = logging.getLogger("piezo_ilc.axis")

DIVERGENCE_PREFIX = "divergence guard: "


@dataclass(frozen=True)
class TrialResult:
    trial_id: int
    update_applied: bool
    reason: str | None
    metrics: TrialMetricsPayload | None
    divergence_reason: str | None


class TrialBookkeeper:
    """Learning decision and ledger records of one axis."""

    def __init__(
        self,
        config: ActuatorConfig,
        ledger: Ledger,
        observer: DaemonObserver,
        learning: LearningLink,
        worker: LearningWorker,
    ) -> None:
        self.config = config
        self._worker = worker
        self._ledger = ledger
        self._observer = observer
        self._learning = learning
        self._table_crc: int | None = None

    def _refusal(self, data: TrialData) -> str | None:
        total = data.samples_received + data.samples_lost
        if data.samples_received == 0:
            return "refused: no samples received in the trial window"
        loss = data.samples_lost / total
        if loss > self.config.max_loss_fraction:
            return (
                f"refused: {data.samples_lost} of {total} samples lost ({loss:.1%}), more than "
                f"max_loss_fraction {self.config.max_loss_fraction:.1%}"
            )
        coverage = float(data.alpha[-1] - data.alpha[0]) / TWO_PI
        if coverage < self.config.min_alpha_coverage_cycles:
            return (
                f"refused: the samples cover {coverage:.3f} cycles of alpha, fewer than "
                f"min_alpha_coverage_cycles {self.config.min_alpha_coverage_cycles}"
            )
        return None

    async def learn_and_record(
        self,
        campaign: CampaignRecord,
        plan: TrialPlan,
        data: TrialData,
        guard: DivergenceGuard,
        started_unix_s: float,
    ) -> TrialResult:
        """Learn from ``data`` (worker thread), commit the trial, publish it."""
        learning = self._learning
        alpha = data.alpha
        position = data.position(self.config.metres_per_count)
        reason = self._refusal(data)
        outcome: WorkerOutcome | None = None
        learned: LearningState | None = None
        metrics: TrialMetricsPayload | None = None
        if reason is None:
            try:
                outcome = await self._worker.learn(
                    learning.settings, learning.state, alpha, position
                )
                learned = LearningState.from_json(outcome.state_json)
                metrics = metrics_payload(outcome.metrics)
            except LearningError as exc:
                reason = f"refused by the learning core: {type(exc).__name__}: {exc}"
        if metrics is None and data.samples_received >= 2:
            try:
                metrics = metrics_payload(
                    await asyncio.to_thread(learning.metrics_only, alpha, position)
                )
            except (LearningError, ValueError, FloatingPointError):
                metrics = None  # too little data even for metrics; the reason says why

        ran_iteration = learning.iteration
        new_state: NewState | None = None
        divergence_reason: str | None = None
        if outcome is not None and learned is not None:
            new_state = NewState(learned.iteration, outcome.state_json, learning.config_json)
        if metrics is not None and self.config.divergence.enabled:
            tripped = guard.observe(
                ran_iteration, plan.profile.mean_hz, metrics.rms_trend_deviation_m
            )
            if tripped is not None:
                best = await asyncio.to_thread(
                    self._ledger.state_for_iteration, self.config.name, tripped.best_iteration
                )
                if best is not None:
                    new_state = NewState(
                        best.iteration, best.state_json, best.config_json, source="revert"
                    )
                    divergence_reason = (
                        f"{DIVERGENCE_PREFIX}{tripped.reason}; reverted to iteration "
                        f"{best.iteration} and paused"
                    )
                    reason = divergence_reason
                    outcome = None
        finished = plan.index + 1 >= campaign.trial_count
        entry = TrialEntry(
            campaign_id=campaign.id,
            actuator=self.config.name,
            trial_index=plan.index,
            iteration=ran_iteration,
            ran_state_id=learning.state_id,
            table_crc32=self._table_crc,
            profile=plan.profile.describe(),
            profile_json=plan.profile.to_json(),
            mean_step_frequency_hz=plan.profile.mean_hz,
            samples_received=data.samples_received,
            samples_lost=data.samples_lost,
            metrics=metrics,
            update_applied=outcome is not None,
            reason=reason,
            started_unix_s=started_unix_s,
            finished_unix_s=time.time(),
        )
        raw = RawSamples(data.time_s, data.alpha, data.counts)
        trial_id, state_id = await asyncio.to_thread(
            self._ledger.record_trial, entry, new_state, raw, finished
        )
        # Committed: only now does memory follow the ledger.
        if outcome is not None and learned is not None:
            learning.adopt(learned, state_id)
            learning.limited = outcome.limited
        elif new_state is not None and new_state.source == "revert":
            reverted = await asyncio.to_thread(
                self._ledger.state_for_iteration, self.config.name, new_state.iteration
            )
            if reverted is not None:
                learning.adopt_stored(reverted)
        self._observer.on_trial(
            TrialPayload(
                actuator=self.config.name,
                campaign_id=campaign.id,
                trial_index=plan.index,
                iteration=ran_iteration,
                profile=entry.profile,
                mean_step_frequency_hz=entry.mean_step_frequency_hz,
                samples_received=entry.samples_received,
                samples_lost=entry.samples_lost,
                metrics=metrics,
                update_applied=entry.update_applied,
                reason=reason,
                time_unix_s=entry.finished_unix_s,
            )
        )
        log.info(
            "axis=%s trial=%d iteration=%d applied=%s rms_td=%s lost=%d reason=%s",
            self.config.name,
            plan.index,
            ran_iteration,
            entry.update_applied,
            "-" if metrics is None else f"{metrics.rms_trend_deviation_m:.3e}",
            data.samples_lost,
            reason or "-",
        )
        return TrialResult(trial_id, entry.update_applied, reason, metrics, divergence_reason)

    async def record_upload(self, crc: int, bank: int) -> None:
        """Record a table set the board accepted and activated; publish the waveform."""
        learning = self._learning
        self._table_crc = crc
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

    def replay_guard(self, guard: DivergenceGuard, rows: list[dict[str, Any]]) -> None:
        """Rebuild the guard's memory from a campaign's committed trials (after restart)."""
        guard.reset()
        for row in rows:
            if row["metrics_json"] is None:
                continue
            rms = float(json.loads(row["metrics_json"])["rms_trend_deviation_m"])
            frequency = float(row["mean_step_frequency_hz"])
            if math.isfinite(rms) and frequency > 0.0:
                guard.observe(int(row["iteration"]), frequency, rms)
            if (row["reason"] or "").startswith(DIVERGENCE_PREFIX):
                guard.reset()
