"""The campaign of one axis: tables, trial, learning, ledger, divergence, recovery.

``CampaignRunner.run`` is the procedure of the method, one iteration per trial:

1. make sure the board holds the current tables (upload to the inactive bank, activate);
2. run the trial: stream the f_alpha profile, cut the telemetry from a cycle boundary to
   the last whole cycle (``service.axis.window.TrialRecorder``);
3. learn in a worker process, judge, commit once, adopt (``service.axis.books``);
4. on divergence (the books reverted to the best state) pause with the reason.

The runner never writes the axis's state: it reports what it does through
``RunnerEvents`` and the axis, the state's only owner, checks and applies it. Board
failures are reported as a fault; the runner then waits for the board with the recovery
policy and pauses, so the operator decides when to continue.
"""

from __future__ import annotations

import asyncio
import contextlib
import logging
import time
from dataclasses import dataclass
from enum import StrEnum
from typing import Protocol

from piezo_ilc.drivers.errors import TableMismatch, UploadRejected
from piezo_ilc.service.api.models import SetParams
from piezo_ilc.service.axis.board import BOARD_FAULTS, AxisBoard, BoardSession
from piezo_ilc.service.axis.books import TrialBooks, replay_guard
from piezo_ilc.service.axis.campaign import Campaign, TrialPlan
from piezo_ilc.service.axis.divergence import DivergenceGuard
from piezo_ilc.service.axis.learning import LearningLink
from piezo_ilc.service.axis.live import LiveValues, TelemetryPublisher
from piezo_ilc.service.axis.recovery import Backoff, RecoveryPolicy
from piezo_ilc.service.axis.window import TrialData, TrialRecorder
from piezo_ilc.service.config import ActuatorConfig, CampaignSettings
from piezo_ilc.service.errors import EStopLatched, LedgerCorruptError, TrialTimeout
from piezo_ilc.service.learning_worker import LearningWorker
from piezo_ilc.service.ledger import CampaignRecord, CampaignStatus, Ledger
from piezo_ilc.service.observer import DaemonObserver
from piezo_ilc.service.timeouts import HALT_TIMEOUT_S, PROBE_TIMEOUT_S, TRIAL_SLACK_S

log = logging.getLogger(__name__)

MAX_TABLE_MISMATCHES = 3  # in a row: then pause, someone else is switching the tables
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
        worker: LearningWorker,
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
        self.learning = LearningLink(config.learning)
        self._campaign: CampaignRecord | None = None
        self._settings: CampaignSettings = config.campaign
        self._plan = Campaign(self._settings)
        self._trial_index = 0
        self._pause_reason: str | None = None
        self._resume_event = asyncio.Event()
        self._waiting_for_resume = False
        self._mismatches = 0  # table mismatches in a row
        self.guard = self._new_guard()
        self._books = TrialBooks(config, ledger, observer, self.learning, worker)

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
        self._settings = settings
        self._plan = Campaign(self._settings)
        self._trial_index = campaign.next_trial_index
        return True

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
        self._settings = self.config.campaign
        self._plan = Campaign(self._settings)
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
        if params.learning_gain is not None:
            # off the loop: a flood of `set` must not delay the loop (an e-stop above all)
            self.learning.use(
                *await asyncio.to_thread(self.learning.with_learning_gain, params.learning_gain)
            )
        if update:
            self._settings = settings
            self._plan = Campaign(settings)
            if self._campaign is not None:
                await asyncio.to_thread(
                    self._ledger.update_campaign_settings,
                    self._campaign.id,
                    settings.model_dump_json(),
                )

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

    async def _pause(self, reason: str) -> None:
        self._pause_reason = None
        self._resume_event.clear()
        self._board.commanded_hz = 0.0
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

    async def _ensure_tables(self, session: BoardSession) -> bool:
        """Upload and activate the current tables unless the board already runs them."""
        tables = self.learning.tables
        crc = tables.crc32()
        if crc == self._board.running_crc:
            return True
        self._events.phase(Phase.UPLOADING)
        self._board.set_step_frequency(0.0)
        try:
            bank = await session.upload_tables(tables.to_dac_codes())
            await session.activate_bank(bank)
        except UploadRejected as exc:
            await self._pause(f"upload rejected by the board ({exc}); the previous tables stay")
            return False
        self._board.running_crc = crc
        await self._books.record_tables(crc, bank)
        return True

    async def run(self) -> bool:
        """Run the remaining trials; True when the campaign finished, False when it ended
        in a fault that needs the operator (the board's e-stop latched)."""
        self._board.check_tables()  # every campaign starts from what the board reports
        while True:
            try:
                await self._run_trials()
            except BOARD_FAULTS as exc:
                if not await self._fault_and_recover(exc):
                    return False
                continue
            await self._board.halt(HALT_TIMEOUT_S)
            self.forget_campaign()
            return True

    async def _run_trials(self) -> None:
        campaign = self._campaign
        assert campaign is not None
        while self._trial_index < campaign.trial_count:
            session = await self._connect()
            if self._pause_reason is not None:
                await self._pause(self._pause_reason)
                continue
            if not await self._ensure_tables(session):
                continue
            plan = self._plan.plan(self._trial_index)
            started = time.time()
            try:
                data = await self._run_trial(session, plan)
            except TableMismatch as exc:
                await self._table_mismatch(plan, exc)
                continue
            self._mismatches = 0
            self._events.phase(Phase.LEARNING)
            closed = await self._books.close_trial(campaign, plan, data, self.guard, started)
            self._trial_index += 1
            self._live.trial_progress = 0.0
            self._progressed()
            if closed.verdict.divergence is not None:
                self.guard.reset()
                self.request_pause(closed.verdict.divergence)
            if self._settings.settle_s > 0.0 and self._trial_index < campaign.trial_count:
                await asyncio.sleep(self._settings.settle_s)

    async def _run_trial(self, session: BoardSession, plan: TrialPlan) -> TrialData:
        self._events.phase(Phase.RUNNING)
        recorder = TrialRecorder(plan.cycles, block_size=session.telemetry_block_size)
        profile = plan.profile
        run_in_s = 1.0 / profile.initial_hz  # at most one cycle to the first boundary
        deadline_s = 2.0 * (profile.duration_s + run_in_s) + TRIAL_SLACK_S
        loop = asyncio.get_running_loop()
        board = self._board
        board.set_step_frequency(profile.initial_hz)
        if not board.enabled:
            await session.enable()
            board.enabled = True
        profile_t0: float | None = None
        publisher = TelemetryPublisher(
            self.config.name,
            self.config.metres_per_count,
            self.learning.learner,
            self._decimation,
            self._live,
            self._observer,
            recorder,
        )
        stream = session.telemetry()
        try:
            async with asyncio.timeout(deadline_s):
                async for chunk in stream:
                    if board.estop_latched():  # seen in the heartbeat, by whoever sent it
                        raise EStopLatched(ESTOP_LATCHED)
                    done = recorder.feed(
                        chunk.time_s, chunk.alpha, chunk.counts, seq=chunk.seq, lost=chunk.lost
                    )
                    now = loop.time()
                    if recorder.started:
                        if profile_t0 is None:
                            profile_t0 = now
                        board.set_step_frequency(float(profile.frequency_at(now - profile_t0)))
                    publisher.feed(chunk, now)
                    if done:
                        break
        except TimeoutError as exc:
            raise TrialTimeout(
                f"trial {plan.index} did not cover {plan.cycles} cycles within {deadline_s:.1f} s"
            ) from exc
        finally:
            stream.close()
            with contextlib.suppress(*BOARD_FAULTS):
                board.set_step_frequency(0.0)
        return recorder.result()

    async def _table_mismatch(self, plan: TrialPlan, exc: TableMismatch) -> None:
        """The board ran other tables than the ones activated: the window is discarded
        (never learned from, never recorded with a CRC the board did not run), the tables
        are uploaded again; a board that keeps being switched behind our back pauses."""
        self._mismatches += 1
        reason = (
            f"table mismatch in trial {plan.index}: the board reported CRC "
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
            self._events.faulted(ESTOP_LATCHED)
            await self.mark_campaign(CampaignStatus.PAUSED, ESTOP_LATCHED)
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
            self._events.faulted(ESTOP_LATCHED)
            await self.mark_campaign(CampaignStatus.PAUSED, ESTOP_LATCHED)
            return False
        await self._pause(f"board back after {reason}; resume to continue")
        return True
