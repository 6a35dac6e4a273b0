"""The axis's books: after a trial, learn (off the loop), judge, commit once, adopt, tell.

``close_trial`` is the I/O around the pure verdict (``service.axis.verdict``): the update
is computed in the learning worker, the verdict is committed in one ledger transaction,
and memory adopts the state by the row id the commit returned, so memory never runs
ahead of what a restart would find.
"""

from __future__ import annotations

import asyncio
import json
import logging
import math
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass

import numpy as np

from piezo_ilc.service.api.models import TrialMetricsPayload, TrialPayload, WaveformPayload
from piezo_ilc.service.axis.banks import BoardTable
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
from piezo_ilc.service.learning import LearningError, RateAwareState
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
    WindowKind,
)
from piezo_ilc.service.observer import DaemonObserver
from piezo_ilc.service.trial_numbers import trial_number

log = logging.getLogger(__name__)

SPEED_STEP_S = 0.01  # an operation window's speed range is measured over steps this long


@dataclass(frozen=True)
class _Row:
    """What a trial row says besides its data and verdict."""

    kind: WindowKind
    campaign_id: int | None
    index: int
    profile: str
    profile_json: str
    mean_hz: float
    started_unix_s: float
    campaign_finished: bool


def _campaign_row(campaign: CampaignRecord, plan: TrialPlan, started_unix_s: float) -> _Row:
    return _Row(
        kind=WindowKind.CAMPAIGN,
        campaign_id=campaign.id,
        index=plan.index,
        profile=plan.profile.describe(),
        profile_json=plan.profile.to_json(),
        mean_hz=plan.profile.mean_hz,
        started_unix_s=started_unix_s,
        campaign_finished=plan.index + 1 >= campaign.trial_count,
    )


@dataclass(frozen=True)
class JudgedTrial:
    """A trial learned from and judged, not committed yet."""

    entry: TrialEntry
    verdict: Verdict
    metrics: TrialMetricsPayload | None
    data: TrialData
    campaign_finished: bool
    learn_s: float


@dataclass(frozen=True)
class WindowProfile:
    """How an operation window walked, as its row describes it."""

    text: str
    json: str
    mean_hz: float
    min_hz: float
    max_hz: float


def describe_window(data: TrialData) -> WindowProfile:
    """The measured f_α of a window: direction, range and mean (|cycles| / duration)."""
    duration = float(data.time_s[-1] - data.time_s[0]) if data.time_s.size > 1 else 0.0
    cycles = data.alpha_span_rad / (2.0 * math.pi)
    mean_hz = cycles / duration if duration > 0.0 else 0.0
    # the speed over 10 ms steps (a sample-to-sample rate is mostly α quantisation)
    # (clipped: a grid point rounded past the last time would index beyond the samples)
    marks = np.unique(np.minimum(np.searchsorted(
        data.time_s, np.arange(float(data.time_s[0]), float(data.time_s[-1]), SPEED_STEP_S)
    ), data.time_s.size - 1)) if duration > 0.0 else np.zeros(0, dtype=np.int64)
    if marks.size > 2:
        rate = np.abs(np.diff(data.alpha[marks]) / np.diff(data.time_s[marks])) / (2.0 * math.pi)
        low, high = float(rate.min()), float(rate.max())
    else:
        low = high = mean_hz
    way = "forward" if data.direction > 0 else "backward"
    text = (f"operation window: {data.cycles} cycles {way}, f_alpha {low:.3g}-{high:.3g} Hz "
            f"(mean {mean_hz:.3g} Hz, {duration:.3g} s)")
    record = {"window": "operation", "cycles": data.cycles, "direction": data.direction,
              "min_hz": low, "max_hz": high, "mean_hz": mean_hz, "duration_s": duration}
    return WindowProfile(text, json.dumps(record, separators=(",", ":")), mean_hz, low, high)


@dataclass(frozen=True)
class ClosedTrial:
    """A committed trial: its verdict, metrics and row ids."""

    verdict: Verdict
    metrics: TrialMetricsPayload | None
    committed: CommittedTrial
    learn_s: float = 0.0  # in the worker (and metrics), wall time
    commit_s: float = 0.0  # the ledger transaction, wall time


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
        # why the board did not run a window as planned (a controlled stop of its own:
        # queue underrun, host timeout) between two board times; None: it did
        self.interruption: Callable[[float, float], str | None] | None = None
        self.interrupted_windows = 0  # windows refused for it, since construction
        self._recorded_tables: set[int] | None = None  # table CRCs with a table_sets row
        self._recorded_at_prune = 0

    async def _learn(
        self, data: TrialData, kind: WindowKind
    ) -> tuple[LearnedUpdate | None, str | None, TrialMetricsPayload | None]:
        """The learning core's update (or its refusal) and the trial's metrics."""
        learning = self._learning
        settings = learning.settings
        if kind is WindowKind.OPERATION:
            settings = learning.scaled_gain(self.config.operation.learning_gain_fraction)
        position = data.position(self.config.metres_per_count)
        try:
            outcome = await self._worker.learn(
                settings, learning.state, data.time_s, data.alpha, position
            )
        except LearningError as exc:
            return None, f"refused by the learning core: {type(exc).__name__}: {exc}", None
        state = RateAwareState.from_json(outcome.state_json)
        update = LearnedUpdate(
            state.iteration, outcome.state_json, outcome.limited, state, outcome.notes
        )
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
        """Learn from a campaign trial, judge, commit it once, adopt, publish."""
        return await self._close(data, guard, _campaign_row(campaign, plan, started_unix_s))

    async def close_window(
        self,
        data: TrialData,
        guard: DivergenceGuard | None,
        index: int,
        started_unix_s: float,
        refusal: str | None = None,
    ) -> ClosedTrial:
        """The same for an operation window (no campaign; ``refusal``: record it without
        learning, e.g. learning in operation is switched off; no ``guard``: not watched)."""
        profile = describe_window(data)
        return await self._close(
            data,
            guard,
            _Row(
                kind=WindowKind.OPERATION,
                campaign_id=None,
                index=index,
                profile=profile.text,
                profile_json=profile.json,
                mean_hz=profile.mean_hz,
                started_unix_s=started_unix_s,
                campaign_finished=False,
            ),
            refusal,
        )

    async def _close(
        self,
        data: TrialData,
        guard: DivergenceGuard | None,
        row: _Row,
        refusal: str | None = None,
    ) -> ClosedTrial:
        return await self.commit(await self._judge(data, guard, row, refusal))

    async def judge_trial(
        self,
        campaign: CampaignRecord,
        plan: TrialPlan,
        data: TrialData,
        guard: DivergenceGuard,
        started_unix_s: float,
        table_crc: int | None = None,
    ) -> JudgedTrial:
        """The first half of ``close_trial``: learn and judge, nothing committed yet (the
        caller may put the new tables on the board while ``commit`` runs). ``table_crc``:
        the selection the board ran during the trial (default: the last recorded)."""
        return await self._judge(data, guard, _campaign_row(campaign, plan, started_unix_s),
                                 table_crc=table_crc)

    async def _judge(
        self,
        data: TrialData,
        guard: DivergenceGuard | None,
        row: _Row,
        refusal: str | None = None,
        table_crc: int | None = None,
    ) -> JudgedTrial:
        learning = self._learning
        began = time.monotonic()
        counts = WindowCounts(data.samples_received, data.samples_lost, data.alpha_span_rad)
        if refusal is None and self.interruption is not None and data.time_s.size:
            refusal = self.interruption(float(data.time_s[0]), float(data.time_s[-1]))
            self.interrupted_windows += refusal is not None
        if refusal is None:
            refusal = screen(counts, self.limits)
        update: LearnedUpdate | None = None
        metrics: TrialMetricsPayload | None = None
        if refusal is None:
            update, refusal, metrics = await self._learn(data, row.kind)
        if metrics is None:
            metrics = await self._metrics_only(data)
        ran_iteration, ran_state_id = learning.iteration, learning.state_id
        tripped = None
        if (guard is not None and metrics is not None and self.config.divergence.enabled
                and row.mean_hz != 0.0):
            tripped = guard.observe(
                ran_iteration, row.mean_hz, metrics.rms_trend_deviation_m, ran_state_id
            )
        verdict = judge(refusal, update, tripped)
        entry = TrialEntry(
            campaign_id=row.campaign_id,
            actuator=self.config.name,
            trial_index=row.index,
            iteration=ran_iteration,
            ran_state_id=ran_state_id,
            table_crc32=self.table_crc if table_crc is None else table_crc,
            profile=row.profile,
            profile_json=row.profile_json,
            mean_step_frequency_hz=row.mean_hz,
            samples_received=data.samples_received,
            samples_lost=data.samples_lost,
            metrics=metrics,
            verdict=verdict.kind,
            reason=verdict.reason,
            started_unix_s=row.started_unix_s,
            finished_unix_s=time.time(),
            kind=row.kind,
        )
        return JudgedTrial(entry, verdict, metrics, data, row.campaign_finished,
                           time.monotonic() - began)

    def state_of(self, judged: JudgedTrial) -> RateAwareState | None:
        """The state a learned verdict leads to (None: the state stays, or a revert,
        whose state is known once committed)."""
        update = judged.verdict.update
        return None if update is None else update.state

    async def commit(self, judged: JudgedTrial) -> ClosedTrial:
        """The second half: one ledger transaction, then memory adopts, then publish."""
        verdict, data = judged.verdict, judged.data
        new_state = (
            None
            if verdict.update is None
            else NewState(verdict.update.iteration, verdict.update.state_json,
                          self._learning.config_json)
        )
        began = time.monotonic()
        committed = await asyncio.to_thread(
            self._ledger.record_trial,
            judged.entry,
            new_state,
            RawSamples(data.time_s, data.alpha, data.counts),
            judged.campaign_finished,
            verdict.revert_to_state_id,
        )
        commit_s = time.monotonic() - began
        await self._adopt(verdict, committed)
        self._publish(judged.entry, verdict)
        return ClosedTrial(verdict, judged.metrics, committed, judged.learn_s, commit_s)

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
            TrialPayload(actuator=entry.actuator, **entry.finished_fields())
        )
        log.info(
            "trial recorded",
            extra={
                "axis": entry.actuator,
                "kind": entry.kind.value,
                "trial": trial_number(entry.trial_index),  # as every surface counts
                "iteration": entry.iteration,
                "verdict": verdict.kind.value,
                "rms_td_m": None if metrics is None else metrics.rms_trend_deviation_m,
                "lost": entry.samples_lost,
                "reason": entry.reason,
            },
        )

    async def record_tables(
        self,
        selection_crc: int,
        selection: tuple[int, int],
        uploads: Sequence[tuple[int, BoardTable, int | None]],
        step_frequency_hz: float,
    ) -> None:
        """Record the tables the board ran (one row per table, with the learned state it
        came from; None: the current one) unless recorded before, and the selection
        running, as the board reported it; publish the waveform."""
        learning = self._learning
        self.table_crc = selection_crc
        if self._recorded_tables is None or self._recorded_at_prune != self._ledger.prunes:
            # (again after a retention pass: the rows of pruned states are gone)
            self._recorded_at_prune = self._ledger.prunes
            rows = await asyncio.to_thread(self._ledger.table_sets, self.config.name)
            self._recorded_tables = {row.crc32 for row in rows}
        for bank, table, state_id in uploads:
            crc = table.tables.crc32()
            if crc in self._recorded_tables:
                continue
            self._recorded_tables.add(crc)
            await asyncio.to_thread(
                self._ledger.record_table_set,
                self.config.name,
                learning.state_id if state_id is None else state_id,
                crc,
                table.tables.length,
                bank,
                learning.limited,
                table.knot_hz,
            )
        self._observer.on_waveform(
            WaveformPayload(
                actuator=self.config.name,
                iteration=learning.iteration,
                table_crc32=selection_crc,
                table_length=learning.learner.nominal.length,
                bank=selection[0],
                theta=learning.theta_at(step_frequency_hz),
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
            if math.isfinite(rms) and row.mean_step_frequency_hz != 0.0:
                guard.observe(row.iteration, row.mean_step_frequency_hz, rms, row.ran_state_id)
        if row.verdict is TrialVerdict.REVERTED:
            guard.reset()
