"""The campaign of one axis: tables, trial, learning, ledger, divergence, recovery.

``CampaignRunner.run`` is the procedure of the method, one iteration per trial:

1. make sure the board holds the current tables (upload to the inactive bank, switch);
2. run the trial: stream the f_alpha profile, cut a window of whole cycles from the
   telemetry, from where the trial's tables took over (``service.axis.window``);
3. learn in a worker process and judge; while the trial commits (once), the board walks
   on, the new tables go to the inactive bank and the board switches to them at the next
   cycle boundary, where the next trial starts (``service.axis.books``, ``switching``);
4. on divergence (the books reverted to the best state) pause with the reason.

With ``settle_s > 0`` the board stands between trials instead (stop-and-go).

The runner never writes the axis's state: it reports what it does through
``RunnerEvents`` and the axis, the state's only owner, checks and applies it. Board
failures are reported as a fault; the runner then waits for the board with the recovery
policy and pauses, so the operator decides when to continue.
"""

from __future__ import annotations

import asyncio
import contextlib
import dataclasses
import logging
import math
import time
from dataclasses import dataclass, field
from enum import StrEnum
from typing import Protocol

import numpy as np

from piezo_ilc.drivers.errors import TableMismatch, UploadRejected
from piezo_ilc.drivers.motion_feed import TimedSegment
from piezo_ilc.drivers.protocol.constants import ALPHA_SCALE_RAD, SAMPLE_RATE_HZ
from piezo_ilc.drivers.stream import TelemetryBatch
from piezo_ilc.service.api.models import SetParams
from piezo_ilc.service.axis.board import (
    BOARD_FAULTS,
    AxisBoard,
    BankSwitch,
    BoardSession,
    TelemetryStream,
    bounded,
)
from piezo_ilc.service.axis.books import JudgedTrial, TrialBooks, replay_guard
from piezo_ilc.service.axis.campaign import (
    Campaign,
    FAlphaProfile,
    TrialPlan,
    inside_travel,
    trial_length_problem,
)
from piezo_ilc.service.axis.divergence import DivergenceGuard
from piezo_ilc.service.axis.learning import LearningLink
from piezo_ilc.service.axis.live import LiveValues, TelemetryPublisher
from piezo_ilc.service.axis.recovery import Backoff, RecoveryPolicy
from piezo_ilc.service.axis.switching import (
    Prepared,
    SwitchAhead,
    TableSwitcher,
    TrialSwitching,
)
from piezo_ilc.service.axis.tasks import cancel_and_wait, failure_of
from piezo_ilc.service.axis.verdict import Verdict
from piezo_ilc.service.axis.window import FIRST_SAMPLE, TWO_PI, TrialData, TrialRecorder
from piezo_ilc.service.config import ActuatorConfig, CampaignSettings, telemetry_rate_hz
from piezo_ilc.service.errors import EStopLatched, LedgerCorruptError, TrialTimeout
from piezo_ilc.service.ledger import CampaignRecord, CampaignStatus, Ledger, TrialVerdict
from piezo_ilc.service.observer import DaemonObserver
from piezo_ilc.service.timeouts import (
    HALT_TIMEOUT_S,
    PROBE_TIMEOUT_S,
    SWITCH_SLACK_S,
    TRIAL_SLACK_S,
)
from piezo_ilc.service.trial_numbers import trial_number

log = logging.getLogger(__name__)

MAX_TABLE_MISMATCHES = 3  # in a row: then pause, someone else is switching the tables
# Trials in a row from which no update could be computed (the learning process dead, every
# window refused): then pause with the reason, rather than walk on for nothing.
MAX_TRIALS_WITHOUT_UPDATE = 3
# A trial records from a lead-in after the board starts walking or new tables take over:
# the start holds the shear piezos' memory of standing, or the voltage step between the
# old and the new tables. Measured at 1 Hz on learned tables (RMS(e_td) over the first
# 0.2 cycle against ~1.0 nm over the rest): from standing 15.8 nm without a lead-in, 1.01
# nm after a quarter cycle; after a switch walking 1.3-2.4 nm in the first 0.2 cycle and
# the floor after it; a 1 Hz window is only 2 cycles, and learning that transient at full
# gain spoilt the 1 Hz knot in about one campaign in four (RMS(e) 7.9 nm at the next
# visit). The lead-ins are short because they cost wall time (a whole cycle after every
# switch: recorded 92.5 % -> 75 % of the default campaign).
LEAD_IN_CYCLES = 0.25  # from standing
# The next trial's f is queued for the board time the current one ends once that is this
# close: inside the motion lead's reach, early enough for a loaded host (0.5 s).
SCHEDULE_AHEAD_S = 0.5
SWITCH_LEAD_IN_CYCLES = 0.2  # after new tables took over while walking
# A selection made for the end of a window takes over this far beyond its end α: two wire
# units of α, so no sample of the window (α at or before its end) runs the new tables.
SWITCH_PAST_END_RAD = 2.0 * ALPHA_SCALE_RAD
ESTOP_LATCHED = (
    "the board's e-stop is latched (sent by this daemon or another node); the daemon does "
    "not clear it: clear_fault, then start"
)


class Phase(StrEnum):
    """What the campaign is doing (the axis maps each onto its state of the same name)."""

    CONNECTING = "connecting"
    UPLOADING = "uploading"
    RUNNING = "running"
    LEARNING = "learning"


@dataclass(frozen=True)
class CampaignProgress:
    """Where the campaign stands (None: no campaign)."""

    campaign_id: int | None
    trial_index: int | None
    trial_count: int | None
    iteration: int


@dataclass
class CampaignTiming:
    """Where a campaign's wall time went (monotonic clock): recorded trial windows, and
    between them learning, uploads and the wait for the cycle boundary of a switch."""

    started: float
    finished: float | None = None
    recorded_s: float = 0.0  # first to last sample of every trial window
    learning_s: list[float] = field(default_factory=list)  # trial end -> committed, adopted
    learn_s: list[float] = field(default_factory=list)  # of which in the learning worker
    commit_s: list[float] = field(default_factory=list)  # of which the ledger transaction
    uploads_s: list[float] = field(default_factory=list)  # on the way between windows
    uploads_ahead_s: list[float] = field(default_factory=list)  # during a trial (not lost)
    boundary_waits_s: list[float] = field(default_factory=list)  # upload done -> switched
    # the update changed the next trial's tables: switched again after it was learned
    updated_switches_s: list[float] = field(default_factory=list)
    # walking through: board time from a window's end to where the next tables took over
    switch_lags_s: list[float] = field(default_factory=list)

    @property
    def wall_s(self) -> float:
        end = self.finished if self.finished is not None else time.monotonic()
        return end - self.started

    def summary(self) -> dict[str, float]:
        wall = self.wall_s
        return {
            "recorded_s": round(self.recorded_s, 3),
            "wall_s": round(wall, 3),
            "recorded_fraction": round(self.recorded_s / wall, 4) if wall > 0 else 0.0,
            "learning_s": round(sum(self.learning_s), 3),
            "learn_s": round(sum(self.learn_s), 3),
            "commit_s": round(sum(self.commit_s), 3),
            "uploads_s": round(sum(self.uploads_s), 3),
            "uploads_ahead_s": round(sum(self.uploads_ahead_s), 3),
            "boundary_waits_s": round(sum(self.boundary_waits_s), 3),
            "switch_lags_s": round(sum(self.switch_lags_s), 3),
            "updated_switches": len(self.updated_switches_s),
        }


class RunnerEvents(Protocol):
    """What a runner tells its axis; the axis owns the state these change."""

    def phase(self, phase: Phase) -> None: ...

    def paused(self, reason: str) -> None: ...

    def faulted(self, reason: str) -> None: ...

    def progressed(self, progress: CampaignProgress) -> None: ...


class CampaignRunner:
    """Runs one axis's campaign; owned by ``service.axis.Axis``."""

    def __init__(
        self,
        config: ActuatorConfig,
        ledger: Ledger,
        board: AxisBoard,
        events: RunnerEvents,
        observer: DaemonObserver,
        live: LiveValues,
        telemetry_decimation: int,
        learning: LearningLink,
        books: TrialBooks,
        recovery: RecoveryPolicy | None = None,
    ) -> None:
        self.config = config
        self._ledger = ledger
        self._board = board
        self._events = events
        self._observer = observer
        self._live = live
        self._decimation = telemetry_decimation
        self._recovery = recovery or RecoveryPolicy(Backoff(), retry_on=BOARD_FAULTS)
        self.learning = learning
        self._campaign: CampaignRecord | None = None
        self._settings: CampaignSettings = config.campaign
        self._plan = Campaign(self._settings)
        self._trial_index = 0
        self._pause_reason: str | None = None
        self._resume_event = asyncio.Event()
        self._waiting_for_resume = False
        self._mismatches = 0  # table mismatches in a row
        self._updates = 0  # trials of the campaign learned from (counted in the ledger)
        self._without_update = 0  # trials in a row refused an update (since a pause)
        self._no_update_reason: str | None = None
        self._turns: dict[int, TrialPlan] = {}  # trials walked the other way than planned
        self.turned_trials = 0  # in all: trials turned at the edge of the travel
        self._walked_per_cycle_m = 0.0  # by the last trial
        self.guard = self._new_guard()
        self._books = books
        self._switcher = TableSwitcher(board, books, learning)
        self.timing = CampaignTiming(time.monotonic())
        self._switching = TrialSwitching(
            config.name, board, books, self._switcher, live,
            timing=lambda: self.timing,
            switch_alpha=self._switch_alpha,
            on_uploading=lambda: self._events.phase(Phase.UPLOADING),
        )

    @property
    def has_campaign(self) -> bool:
        return self._campaign is not None

    def _new_guard(self) -> DivergenceGuard:
        d = self.config.divergence
        return DivergenceGuard(
            growth_tolerance=d.growth_tolerance,
            window=d.window,
            frequency_match=d.frequency_match,
            absolute_tolerance=d.absolute_tolerance_m,
        )

    def _progressed(self) -> None:
        campaign = self._campaign
        self._events.progressed(
            CampaignProgress(
                campaign_id=None if campaign is None else campaign.id,
                trial_index=None if campaign is None else self._trial_index,
                trial_count=None if campaign is None else campaign.trial_count,
                iteration=self.learning.iteration,
            )
        )

    # -- loading and campaign bookkeeping -----------------------------------------------
    async def load(self) -> None:
        """Adopt the last committed learned state and the unfinished campaign, if any."""
        name = self.config.name
        stored = await asyncio.to_thread(self._ledger.latest_state, name)
        if stored is None:
            state_id = await asyncio.to_thread(
                self._ledger.save_state, name, None, self.learning.initial_new_state()
            )
            self.learning.adopt_initial(state_id)
        else:
            self.learning.adopt_stored(stored)
        campaign = await asyncio.to_thread(self._ledger.open_campaign, name)
        if campaign is not None and await self._adopt_campaign(campaign):
            rows = await asyncio.to_thread(self._ledger.trial_rows, name)
            replay_guard(self.guard, [r for r in rows if r.campaign_id == campaign.id])
        elif self._campaign is not None:
            self.forget_campaign()  # it was finished (or closed) by a commit we did not see
        self._progressed()

    async def _adopt_campaign(self, campaign: CampaignRecord) -> bool:
        """Continue ``campaign``; one whose stored settings do not decode is aborted (the
        row stays as it is but for its status) so that a new one can start."""
        try:
            settings = CampaignSettings.model_validate_json(campaign.settings_json)
        except ValueError as exc:
            reason = f"stored settings do not decode ({exc.__class__.__name__}); aborted"
            log.error(
                "unreadable campaign aborted",
                extra={"axis": self.config.name, "campaign": campaign.id, "reason": reason},
            )
            await asyncio.to_thread(
                self._ledger.set_campaign_status, campaign.id, CampaignStatus.ABORTED, reason
            )
            return False
        self._campaign = campaign
        self._replan(settings)
        self._trial_index = campaign.next_trial_index
        return True

    @property
    def next_trial_index(self) -> int:
        """The trial a start runs next (0-based)."""
        return self._trial_index

    @property
    def campaign_settings(self) -> CampaignSettings:
        """The settings of the campaign a start continues (or opens)."""
        return self._settings

    async def prepare_campaign(self) -> None:
        """Before ``run``: open a new campaign unless an unfinished one continues.

        Memory is first re-read from the ledger: a task cancelled while its trial was being
        committed (the worker thread finishes the transaction regardless) must not make the
        next run repeat a trial the ledger already holds.
        """
        await self.load()
        if self._campaign is None:
            record = await asyncio.to_thread(
                self._ledger.start_campaign,
                self.config.name,
                self._settings.trials,
                self._settings.model_dump_json(),
            )
            if not await self._adopt_campaign(record):  # pragma: no cover - our own JSON
                raise LedgerCorruptError(f"campaign {record.id} does not read back")
            self.guard.reset()
        await self.mark_campaign(CampaignStatus.RUNNING, None)
        self._progressed()

    async def mark_campaign(self, status: CampaignStatus, reason: str | None) -> None:
        if self._campaign is not None:
            await asyncio.to_thread(
                self._ledger.set_campaign_status, self._campaign.id, status, reason
            )

    def forget_campaign(self) -> None:
        self._campaign = None
        self._trial_index = 0
        self._replan(self.config.campaign)
        self._progressed()

    async def apply_params(self, params: SetParams) -> None:
        """Validate and adopt new parameters (raises ValueError naming what is wrong).

        Everything is validated before anything changes, so a refused ``set`` leaves the
        axis as it was.
        """
        update: dict[str, object] = {}
        if params.cycles_per_trial is not None:
            update["cycles_per_trial"] = params.cycles_per_trial
        if params.step_frequencies_hz is not None:
            update["step_frequencies_hz"] = params.step_frequencies_hz
        settings = CampaignSettings.model_validate(self._settings.model_dump() | update)
        if update:
            self._check_trials_can_be_learned(settings)
        if params.learning_gain is not None:
            # off the loop: a flood of `set` must not delay the loop (an e-stop above all)
            self.learning.use(
                *await asyncio.to_thread(self.learning.with_learning_gain, params.learning_gain)
            )
        if update:
            self._replan(settings)
            if self._campaign is not None:
                await asyncio.to_thread(
                    self._ledger.update_campaign_settings,
                    self._campaign.id,
                    settings.model_dump_json(),
                )

    def _check_trials_can_be_learned(self, settings: CampaignSettings) -> None:
        """ValueError when a trial of ``settings`` is too short to learn from with this
        board's telemetry rate (``campaign.trial_length_problem``, the configuration's
        rule too)."""
        problem = trial_length_problem(settings, self.learning.learner.config,
                                       telemetry_rate_hz(self.config.fd))
        if problem is not None:
            raise ValueError(problem)

    # -- pausing ------------------------------------------------------------------------
    def request_pause(self, reason: str) -> None:
        self._pause_reason = reason

    def resume(self) -> bool:
        """Let a paused campaign continue; False when it is not waiting for a resume."""
        if not self._waiting_for_resume:
            return False
        self._resume_event.set()
        # Leave PAUSED at once (the task wakes a moment later): CONNECTING is the state
        # in which the axis makes sure of its board before the next upload or trial.
        self._events.phase(Phase.CONNECTING)
        return True

    def _replan(self, settings: CampaignSettings) -> None:
        """Plan trials from ``settings``; no turn decided for the old plan stands."""
        self._settings = settings
        self._plan = Campaign(settings)
        self._turns.clear()

    def _per_cycle_m(self) -> float:
        """The mover's walk per cycle [m] for travel checks: the learned step size, or
        what the last trial walked when that was more."""
        return max(TWO_PI * self.learning.step_size, self._walked_per_cycle_m)

    def _trial_plan(self, index: int, position_m: float | None) -> TrialPlan | None:
        """Trial ``index`` as it is walked: as planned, or turned when its planned
        direction would leave the soft limits from ``position_m`` (machine frame; None:
        unknown, the plan stands unless decided already); None when neither direction
        fits. Decided once per trial (the walk between trials follows it), until a
        pause."""
        decided = self._turns.get(index)
        if decided is not None or position_m is None:
            return decided or self._plan.plan(index)
        planned = self._plan.plan(index)
        operation = self.config.operation
        walked = inside_travel(planned, position_m, self._per_cycle_m(),
                               operation.min_position_m, operation.max_position_m)
        if walked is None:
            return None
        if walked.profile.direction != planned.profile.direction:
            self.turned_trials += 1
            log.info("campaign turned at the edge of the travel", extra={
                "axis": self.config.name, "trial": trial_number(index),
                "position_m": position_m, "step_frequency_hz": walked.profile.initial_hz})
        self._turns[index] = walked
        return walked

    def _edge_reason(self) -> str:
        operation = self.config.operation
        position = self._live.machine_position_m
        where = "" if position is None else f" at {position * 1e6:.1f} µm (machine frame)"
        return (
            f"trial {trial_number(self._trial_index)} cannot be walked from{where} inside "
            f"the soft limits [{operation.min_position_m:.6g}, {operation.max_position_m:.6g}]"
            " m in either direction: stop, move the stage towards the middle (or shorten "
            "the trials with set), then start: the campaign continues with this trial")

    async def _pause(self, reason: str) -> None:
        self._turns.clear()  # the stage may move while paused: decided again after it
        self._pause_reason = None
        self._without_update = 0  # the operator's resume gives the learning a new chance
        self._resume_event.clear()
        self._board.commanded_hz = 0.0  # the board stands (the caller stopped it)
        await self.mark_campaign(CampaignStatus.PAUSED, reason)
        self._events.paused(reason)
        self._waiting_for_resume = True
        try:
            await self._resume_event.wait()
        finally:
            self._waiting_for_resume = False
        await self.mark_campaign(CampaignStatus.RUNNING, None)

    # -- the campaign -------------------------------------------------------------------
    async def _connect(self) -> BoardSession:
        if self._board.session is None:
            self._events.phase(Phase.CONNECTING)
        return await self._board.connect()

    @property
    def _walking(self) -> bool:
        return self._board.enabled and self._board.commanded_hz != 0.0

    def _stand(self) -> None:
        """Bring the walking board to a stand (f_α 0; clamped, enabled)."""
        if self._board.session is not None:
            self._board.set_step_frequency(0.0)

    def _switch_alpha(self) -> float | None:
        """Where a selection made now takes over: walking, at once (the latest α seen: the
        board switches at the first sample at or beyond it, a trial is any whole-cycle
        window, so nothing waits for a cycle boundary); standing, at once anyway."""
        return self._live.alpha_rad if self._walking else None

    async def _tables_for_trial(self, session: BoardSession, plan: TrialPlan) -> float | None:
        """Make sure the board runs the model's tables at the trial's first step frequency;
        the α the trial may start at (``FIRST_SAMPLE``: any sample; while walking, where
        the new tables took over), or None when the board refused the upload (paused)."""
        frequency = plan.profile.initial_hz
        # a switch given up (a trial's follower cancelled at its end, a timed-out switch)
        # may still have taken over on the board: believe only what its heartbeat says
        self._board.check_tables()
        if not self._switcher.needed(frequency):
            return FIRST_SAMPLE
        self._events.phase(Phase.UPLOADING)
        walking = self._walking
        started = time.monotonic()
        try:
            prepared = await self._switcher.upload(session, frequency)
        except UploadRejected as exc:
            self._stand()
            await self._pause(f"upload rejected by the board ({exc}); the previous tables stay")
            return None
        uploaded_at = time.monotonic()
        switch = await bounded(
            self._switcher.switch(session, prepared, self._switch_alpha()),
            (1.0 / abs(self._board.commanded_hz) if walking else 0.0) + SWITCH_SLACK_S,
            "bank switch",
        )
        self.timing.uploads_s.append(uploaded_at - started)
        if walking:
            self.timing.boundary_waits_s.append(time.monotonic() - uploaded_at)
            return switch.alpha_rad
        return FIRST_SAMPLE

    async def run(self) -> bool:
        """Run the remaining trials; True when the campaign finished, False when it ended
        in a fault that needs the operator (the board's e-stop latched)."""
        self._board.check_tables()  # every campaign starts from what the board reports
        self.timing = CampaignTiming(time.monotonic())
        self._turns.clear()  # decided from where the mover is now
        if self._campaign is not None:
            self._updates = await asyncio.to_thread(
                self._ledger.learned_trials, self._campaign.id)
        while True:
            try:
                await self._run_trials()
            except BOARD_FAULTS as exc:
                if not await self._fault_and_recover(exc):
                    return False
                continue
            await self._board.halt(HALT_TIMEOUT_S)
            self.timing.finished = time.monotonic()
            if self._updates == 0:
                await self._end_without_update()
                return False
            log.info("campaign finished", extra={"axis": self.config.name,
                                                 **self.timing.summary()})
            self.forget_campaign()
            return True

    async def _end_without_update(self) -> None:
        """Every trial walked, none learned from: not a finished campaign. It is closed
        (aborted, with the reason; a new start opens a new one) and the axis faults."""
        reason = (
            "campaign ended without a single update: no trial could be learned from "
            f"(last: {self._no_update_reason})"
        )
        log.error("campaign without an update", extra={"axis": self.config.name,
                                                         "reason": reason})
        await self.mark_campaign(CampaignStatus.ABORTED, reason)
        self.forget_campaign()
        self._events.faulted(reason)

    def _finishes_campaign(self, judged: JudgedTrial) -> JudgedTrial:
        """``judged`` as it is committed: the last trial finishes the campaign in the
        ledger only when the campaign learned at least once (else run() closes it)."""
        if (judged.campaign_finished and self._updates == 0
                and judged.verdict.kind is not TrialVerdict.LEARNED):
            return dataclasses.replace(judged, campaign_finished=False)
        return judged

    def _count_update(self, verdict: Verdict, trial_count: int) -> None:
        """Count the committed trial's update; pause after too many trials in a row
        without one (the reason names the last refusal)."""
        if verdict.kind is TrialVerdict.LEARNED:
            self._updates += 1
            self._without_update = 0
            return
        if verdict.kind is not TrialVerdict.REFUSED:
            return  # a revert is the guard's decision, not a missing update
        self._without_update += 1
        self._no_update_reason = verdict.reason
        if self._without_update >= MAX_TRIALS_WITHOUT_UPDATE and (
            self._trial_index < trial_count
        ):
            self.request_pause(
                f"no update could be computed in {self._without_update} trials in a row "
                f"(last: {verdict.reason}); resume to try again"
            )

    def _between_hz(self, plan: TrialPlan, count: int) -> float:
        """f_α while the next tables are learned and switched in: walk on at the next
        trial's first step frequency (its tables are those of that f, and it starts the
        moment they take over); stand when the board is to stand between trials or
        nothing follows."""
        if self._settings.settle_s > 0.0 or plan.index + 1 >= count or (
            self._pause_reason is not None
        ):
            return 0.0
        per_cycle = self._per_cycle_m()
        position = self._live.machine_position_m
        after = (None if position is None
                 else position + plan.profile.direction * plan.cycles * per_cycle)
        following_plan = self._trial_plan(plan.index + 1, after)
        if following_plan is None:
            return 0.0  # it cannot be walked from there: it pauses, from standing
        following = following_plan.profile
        if following.direction != plan.profile.direction:
            return 0.0  # a reversal starts from standing (its window then has a lead-in)
        return following.initial_hz

    async def _run_trials(self) -> None:
        campaign = self._campaign
        assert campaign is not None
        # Walking through, the next trial's telemetry is subscribed to before its tables
        # switch, and the trial starts where they took over (``start``), or, when the
        # tables did not change, with the first sample after the last trial.
        stream: TelemetryStream | None = None
        start: float | None = None  # None: the tables still have to be made sure of
        carried: TelemetryBatch | None = None  # the last window's samples after its end
        try:
            while self._trial_index < campaign.trial_count:
                session = await self._connect()
                if self._pause_reason is not None:
                    _closed(stream)
                    stream, start = None, None
                    self._stand()
                    await self._pause(self._pause_reason)
                    continue
                plan = self._trial_plan(self._trial_index, self._live.machine_position_m)
                if plan is None:  # at the travel's edge, and walking back does not fit either
                    _closed(stream)
                    stream, start, carried = None, None, None
                    self._stand()
                    await self._pause(self._edge_reason())
                    continue
                if stream is None:
                    stream = session.telemetry()
                if start is None:
                    start = await self._tables_for_trial(session, plan)
                    if start is None:  # the board refused the upload: paused
                        _closed(stream)
                        stream = None
                        continue
                started = time.time()
                between = self._between_hz(plan, campaign.trial_count)
                # walking through from a steady trial (no knot switches of its own), the
                # next trial's tables go into the free banks while it runs and are selected
                # for the α where its window ends
                ahead = (self._switching.switch_ahead(session, between, plan.index)
                         if between != 0.0 and plan.profile.steady else None)
                ran_crc = self._board.running_crc  # a steady trial's, all through
                try:
                    data, tail = await self._run_trial(session, plan, stream, start, between,
                                                       ahead, carried)
                except TableMismatch as exc:
                    await _cancelled(ahead, f"{self.config.name}: switch ahead")
                    _closed(stream)
                    stream, start, carried = None, None, None  # tables made sure of again
                    await self._table_mismatch(plan, exc)
                    continue
                except BaseException:
                    await _cancelled(ahead, f"{self.config.name}: switch ahead")
                    raise
                self._mismatches = 0
                if ahead is None:  # knot switches during the trial: the last one confirmed
                    ran_crc = self._board.running_crc  # (checked against the heartbeat)
                _closed(stream)
                stream, start, carried = None, None, None
                self.timing.recorded_s += data.duration_s
                if data.counts.size > 1 and data.cycles > 0:
                    self._walked_per_cycle_m = abs(float(data.counts[-1] - data.counts[0])) * (
                        self.config.metres_per_count / data.cycles)
                if between != 0.0:
                    # the next window may start inside the samples after this one's end
                    stream, carried = session.telemetry(), tail
                start = await self._learn_and_switch(
                    session, campaign, plan, data, started, walking=between != 0.0,
                    ran_crc=ran_crc, switched_ahead=None if ahead is None else ahead.task)
                if between != 0.0 and start is not None and math.isfinite(start):
                    end = data.start_alpha + data.direction * TWO_PI * data.cycles
                    self.timing.switch_lags_s.append(
                        data.direction * (start - end) / (TWO_PI * abs(between)))
                if self._settings.settle_s > 0.0 and self._trial_index < campaign.trial_count:
                    self._stand()
                    await asyncio.sleep(self._settings.settle_s)
        finally:
            _closed(stream)

    async def _learn_and_switch(
        self,
        session: BoardSession,
        campaign: CampaignRecord,
        plan: TrialPlan,
        data: TrialData,
        started_unix_s: float,
        walking: bool,
        ran_crc: int | None,
        switched_ahead: asyncio.Task[tuple[Prepared, BankSwitch] | None] | None = None,
    ) -> float | None:
        """Learn from the trial and commit it, walking on while the next trial's tables go
        in (``switching.TrialSwitching``); count it. Returns where the next trial may start
        (None: its tables still have to be made sure of). A board fault while switching
        is raised only after the committed trial was counted: recovery continues with
        the next trial, never the committed one again."""
        self._events.phase(Phase.LEARNING)
        began = time.monotonic()
        index = self._trial_index
        following = index + 1 < campaign.trial_count
        next_plan = self._trial_plan(index + 1, None) if following else None
        next_hz = None if next_plan is None else next_plan.profile.initial_hz

        async def judge() -> JudgedTrial:
            judged = await self._books.judge_trial(campaign, plan, data, self.guard,
                                                   started_unix_s, table_crc=ran_crc)
            return self._finishes_campaign(judged)

        between = await self._switching.learn_and_switch(session, judge, walking, next_hz,
                                                         index, switched_ahead)
        closed = between.closed
        self.timing.learning_s.append(time.monotonic() - began)
        self.timing.learn_s.append(closed.learn_s)
        self.timing.commit_s.append(closed.commit_s)
        self._trial_index += 1
        self._live.trial_progress = 0.0
        self._progressed()
        self._count_update(closed.verdict, campaign.trial_count)
        if closed.verdict.divergence is not None:
            self.guard.reset()
            self.request_pause(closed.verdict.divergence)
        if between.board_error is not None:
            raise between.board_error
        return between.start_alpha

    async def _run_trial(
        self,
        session: BoardSession,
        plan: TrialPlan,
        stream: TelemetryStream,
        start_alpha: float,
        after_hz: float,
        ahead: SwitchAhead | None = None,
        carried: TelemetryBatch | None = None,
    ) -> tuple[TrialData, TelemetryBatch | None]:
        """Record the trial from ``start_alpha`` on (``carried``: samples before the
        stream's, published already); leave the board at ``after_hz`` and, with ``ahead``,
        the next tables selected from the window's end. Returns the window and the samples
        after its end in the batch that completed it."""
        self._events.phase(Phase.RUNNING)
        profile = plan.profile
        board = self._board
        walking = self._walking
        # the window starts a lead-in after the board starts walking, or after the new
        # tables took over (start_alpha; campaigns walk forward); at once on the same
        # tables walking on
        lead_in_cycles = LEAD_IN_CYCLES
        if walking:
            lead_in_cycles = SWITCH_LEAD_IN_CYCLES if start_alpha != FIRST_SAMPLE else 0.0
        run_in_s = (1.0 + lead_in_cycles) / abs(profile.initial_hz)  # lead-in, a cycle to start
        deadline_s = 2.0 * (profile.duration_s + run_in_s) + TRIAL_SLACK_S
        loop = asyncio.get_running_loop()
        if not board.enabled:
            await session.enable()
            board.enabled = True
        steady = profile.steady
        profile_start_s: float | None = None
        if not steady:
            # a varying profile is queued on the board whole, from lead ahead: it runs on
            # the board's clock, and the window is cut from what it ran
            profile_start_s = self._queue_profile(session, profile)
        elif not walking:  # queued once enabled: a board not enabled refuses motion
            board.set_step_frequency(profile.initial_hz)
        # the trial's f is queued on the board lead ahead: no sample before it is the trial's
        recorder = TrialRecorder(plan.cycles, session.telemetry_block_size, start_alpha,
                                 direction=profile.direction,
                                 lead_in_rad=TWO_PI * lead_in_cycles,
                                 not_before_s=board.frequency_effective_s)
        profile_t0 = profile_start_s  # board time of the profile's t = 0
        # a steady trial's end is known ahead: the next f is queued for that board time
        scheduled = False
        following: asyncio.Task[None] | None = None  # the tables following f across knots
        publisher = TelemetryPublisher(
            self.config.name,
            self.config.metres_per_count,
            self.learning.step_size,
            self._decimation,
            self._live,
            self._observer,
            recorder,
        )
        tail: TelemetryBatch | None = None
        try:
            if carried is not None and len(carried):
                recorder.feed(carried.time_s, carried.alpha_rad, carried.counts,
                              seq=carried.seq, lost=0)
            async with asyncio.timeout(deadline_s):
                async for chunk in stream:
                    if board.estop_latched():  # seen in the heartbeat, by whoever sent it
                        raise EStopLatched(ESTOP_LATCHED)
                    # the latest heartbeat shows a selection the host did not activate (one
                    # first seen before this window, still running): no sample of it is the
                    # trial's, whatever a stream reported earlier
                    mismatch = session.table_mismatch()
                    if mismatch is not None:
                        raise mismatch
                    done = recorder.feed(
                        chunk.time_s, chunk.alpha, chunk.counts, seq=chunk.seq, lost=chunk.lost
                    )
                    if recorder.started:
                        if profile_t0 is None:
                            first = recorder.first_time_s
                            profile_t0 = float(chunk.time_s[0]) if first is None else first
                        elapsed = float(chunk.time_s[-1]) - profile_t0
                        frequency = float(profile.frequency_at(elapsed))
                        if steady and not scheduled:
                            board.set_step_frequency(frequency)
                            if steady and after_hz != 0.0:  # the last trial walks on
                                scheduled = self._schedule_after(recorder, chunk, frequency,
                                                                 after_hz, ahead)
                        following = self._switching.follow(session, frequency, following)
                    publisher.feed(chunk, loop.time())
                    if done:
                        tail = _after_window(chunk, recorder)
                        if ahead is not None:
                            ahead.finish()
                        break
            # a knot switch that failed as the trial ended still ends it as a board fault
            failed = None if following is None else failure_of(following)
            if failed is not None:
                raise failed
            # the row will name the selection last confirmed; the heartbeat must agree
            # (a switch given up as the trial ended may have taken over after all)
            # (or the next tables, selected for the window's end: none of its samples;
            # the driver judges that they took over there, not earlier)
            mismatch = session.table_mismatch()
            if mismatch is not None:
                raise mismatch
            reported = session.reported_crc()
            if reported != board.running_crc and (ahead is None or reported != ahead.crc):
                raise TableMismatch(board.running_crc or 0, reported or 0,
                                    session.running_selection())
        except TimeoutError as exc:
            raise TrialTimeout(
                f"trial {trial_number(plan.index)} did not cover {plan.cycles} cycles within "
                f"{deadline_s:.1f} s"
            ) from exc
        finally:
            with contextlib.suppress(*BOARD_FAULTS):
                # walk on while the next tables are learned (or stand, on any failure);
                # a change already queued for the trial's end is not repeated
                if not (scheduled and recorder.done):
                    board.set_step_frequency(after_hz if recorder.done else 0.0)
            await cancel_and_wait(following, f"{self.config.name}: knot switch of trial "
                                             f"{plan.index}")
        return recorder.result(), tail

    def _queue_profile(self, session: BoardSession, profile: FAlphaProfile) -> float:
        """Queue a varying f_α profile from ``lead`` ahead, then walk on at its last f
        (until the window is complete); the board time the profile starts."""
        segments: list[TimedSegment] = []
        f = math.nan
        for segment in profile.segments:
            if segment.start_hz != f:  # a jump: one board tick
                segments.append(TimedSegment(1.0 / SAMPLE_RATE_HZ, segment.start_hz))
            segments.append(TimedSegment(segment.duration_s, segment.end_hz))
            f = segment.end_hz
        start_s = session.queue_motion(segments, session.board_time_now() + session.lead_s)
        self._board.frequency_effective_s = start_s
        self._board.set_step_frequency(profile.final_hz, at_time_s=start_s + profile.duration_s)
        self._board.frequency_effective_s = start_s
        return start_s

    def _schedule_after(self, recorder: TrialRecorder, chunk: TelemetryBatch,
                        frequency_hz: float, after_hz: float,
                        ahead: SwitchAhead | None = None) -> bool:
        """Queue ``after_hz`` for the board time the steady trial's window ends, once that
        is within the lead (walking through: the board changes f exactly there, no time
        at the old f is lost), and release ``ahead``'s selection for just beyond the
        window's end α; True once queued."""
        end_alpha, now = recorder.end_alpha, self._board.board_time_now()
        if end_alpha is None or now is None or frequency_hz == 0.0:
            return False
        to_go = (end_alpha - float(chunk.alpha[-1])) / (TWO_PI * frequency_hz)
        end_s = float(chunk.time_s[-1]) + max(0.0, to_go)
        if end_s - now > SCHEDULE_AHEAD_S:
            return False
        self._board.set_step_frequency(after_hz, at_time_s=end_s)
        if ahead is not None:
            ahead.release(end_alpha + recorder.direction * SWITCH_PAST_END_RAD, end_s - now)
        return True

    async def _table_mismatch(self, plan: TrialPlan, exc: TableMismatch) -> None:
        """The board ran other tables than the ones activated: the window is discarded
        (never learned from, never recorded with a CRC the board did not run), the tables
        are uploaded again; a board that keeps being switched behind our back pauses."""
        self._mismatches += 1
        reason = (
            f"table mismatch in trial {trial_number(plan.index)}: the board reported CRC "
            f"{exc.reported:#010x}, the daemon activated {exc.expected:#010x}; the window is "
            "discarded and the tables uploaded again"
        )
        log.warning("table mismatch", extra={"axis": self.config.name, "reason": reason})
        self._events.faulted(reason)
        self._board.running_crc = None
        self._board.set_step_frequency(0.0)
        if self._mismatches >= MAX_TABLE_MISMATCHES:
            self._mismatches = 0
            self.request_pause(
                f"{MAX_TABLE_MISMATCHES} table mismatches in a row (another node keeps "
                f"changing the board's tables?); last: {reason}"
            )

    async def _fault_and_recover(self, exc: BaseException) -> bool:
        """Report the fault, bring the board to rest and wait for it; then pause. False
        (and no waiting) when the board's e-stop is latched: only the operator clears it."""
        reason = f"board fault: {type(exc).__name__}: {exc}"
        log.warning("board fault", extra={"axis": self.config.name, "reason": reason})
        if self._board.estop_latched():
            # recorded first: the state says FAULT only once nothing is left to do
            await self.mark_campaign(CampaignStatus.PAUSED, ESTOP_LATCHED)
            self._events.faulted(ESTOP_LATCHED)
            return False
        self._events.faulted(reason)
        await self._board.halt(PROBE_TIMEOUT_S)
        await self._board.close()
        await self.mark_campaign(CampaignStatus.PAUSED, reason)
        recovered = await self._recovery.recover(self._board.probe, self.config.name)
        log.info(
            "board back",
            extra={"axis": self.config.name, "attempts": recovered.attempts,
                   "waited_s": recovered.waited_s},
        )
        self._board.adopt(recovered.value)
        if self._board.estop_latched():
            await self.mark_campaign(CampaignStatus.PAUSED, ESTOP_LATCHED)
            self._events.faulted(ESTOP_LATCHED)
            return False
        await self._pause(f"board back after {reason}; resume to continue")
        return True


def _after_window(chunk: TelemetryBatch, recorder: TrialRecorder) -> TelemetryBatch | None:
    """The samples of ``chunk`` beyond the finished window's end α (None: none)."""
    end = recorder.end_alpha
    if end is None:
        return None
    d = recorder.direction
    beyond = np.flatnonzero(d * chunk.alpha_rad > d * end)
    if beyond.size == 0:
        return None
    k = int(beyond[0])
    return TelemetryBatch(chunk.seq[k:], chunk.time_s[k:], chunk.alpha_rad[k:],
                          chunk.counts[k:], 0)


async def _cancelled(ahead: SwitchAhead | None, context: str) -> None:
    """End a switch ahead whose trial failed (a selection it sent stays the board's: a
    board that stops walking takes it over at once, and the heartbeat shows it)."""
    if ahead is not None:
        await cancel_and_wait(ahead.task, context)


def _closed(stream: TelemetryStream | None) -> None:
    """Close a telemetry subscription, if any; the stream variable becomes None."""
    if stream is not None:
        stream.close()
