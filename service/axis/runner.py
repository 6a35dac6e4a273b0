"""The campaign of one axis: tables, trial, learning, ledger, divergence, recovery.

``CampaignRunner.run`` is the procedure of the method, one iteration per trial:

1. make sure the board holds the current tables (upload to the inactive bank, activate);
2. run the trial: stream the f_alpha profile, cut the telemetry from a cycle boundary to
   the last whole cycle (``service.trial.TrialRecorder``);
3. learn in a worker process (the event loop keeps ISO-TP and the set-point stream fed);
4. commit the trial, its learned state and raw samples in one ledger transaction, and
   only then adopt the new state in memory;
5. feed the divergence guard; on divergence revert to the best state and pause.

Board failures put the axis in FAULT, stop the motion, keep the learned state and retry
the board until it answers again, then pause so the operator decides when to continue.
"""

from __future__ import annotations

import asyncio
import contextlib
import logging
import time
from collections.abc import Awaitable, Callable
from typing import TypeVar

from piezo_ilc.drivers.errors import BoardError, UploadRejected
from piezo_ilc.service.api.models import AxisState, SetParams
from piezo_ilc.service.axis.board import BoardSession
from piezo_ilc.service.axis.bookkeeping import TrialBookkeeper
from piezo_ilc.service.axis.campaign import Campaign, TrialPlan
from piezo_ilc.service.axis.divergence import DivergenceGuard
from piezo_ilc.service.axis.learning import LearningLink
from piezo_ilc.service.axis.live import LiveValues, TelemetryPublisher
from piezo_ilc.service.axis.window import TrialData, TrialRecorder
from piezo_ilc.service.config import ActuatorConfig, CampaignSettings
from piezo_ilc.service.errors import BoardUnresponsive, TrialDataError, TrialTimeout
from piezo_ilc.service.learning_worker import LearningWorker
from piezo_ilc.service.ledger import CampaignRecord, Ledger
from piezo_ilc.service.observer import DaemonObserver
from piezo_ilc.service.timeouts import (
    CONNECT_TIMEOUT_S,
    HALT_TIMEOUT_S,
    PROBE_TIMEOUT_S,
    RECOVERY_FIRST_RETRY_S,
    TRIAL_SLACK_S,
)

log = logging.getLogger("piezo_ilc.axis")

T = TypeVar("T")

# What "the board is away or misbehaving" means to an axis: the driver's errors and the
# daemon's own verdicts on board behaviour. Builtins (OSError, TimeoutError) are not in it:
# a host bug that raises one must surface as an internal error, not as a board fault.
BOARD_FAULTS: tuple[type[BaseException], ...] = (
    BoardError,
    BoardUnresponsive,
    TrialTimeout,
    TrialDataError,
)


async def bounded(operation: Awaitable[T], timeout_s: float, what: str) -> T:
    """``operation`` within ``timeout_s``, else BoardUnresponsive naming ``what``."""
    scope = asyncio.timeout(timeout_s)
    try:
        async with scope:
            return await operation
    except TimeoutError as exc:
        if not scope.expired():
            raise  # the operation's own timeout (a driver BoardTimeout), not ours
        raise BoardUnresponsive(f"{what}: no answer within {timeout_s:g} s") from exc


class CampaignRunner:
    """Runs one axis's campaign; owned by ``service.axis.Axis``."""

    def __init__(
        self,
        config: ActuatorConfig,
        ledger: Ledger,
        open_session: Callable[[ActuatorConfig], Awaitable[BoardSession]],
        observer: DaemonObserver,
        set_state: Callable[[AxisState, str | None], None],
        live: LiveValues,
        telemetry_decimation: int,
        worker: LearningWorker,
    ) -> None:
        self.config = config
        self._ledger = ledger
        self._open = open_session
        self._observer = observer
        self._set_state = set_state
        self._live = live
        self._decimation = telemetry_decimation
        self.learning = LearningLink(config.learning)
        self.campaign: CampaignRecord | None = None
        self._settings: CampaignSettings = config.campaign
        self._plan = Campaign(self._settings)
        self.trial_index = 0
        self._session: BoardSession | None = None
        self._enabled = False
        self._board_crc: int | None = None
        self._pause_reason: str | None = None
        self._resume_event = asyncio.Event()
        self._waiting_for_resume = False
        self.guard = self._new_guard()
        self._books = TrialBookkeeper(config, ledger, observer, self.learning, worker)

    def board_faults(self) -> list[str]:
        """Fault bits latched on the board, as its latest heartbeat reports them."""
        return [] if self._session is None else self._session.board_faults()

    @property
    def iteration(self) -> int:
        return self.learning.iteration

    def _new_guard(self) -> DivergenceGuard:
        d = self.config.divergence
        return DivergenceGuard(
            growth_tolerance=d.growth_tolerance,
            window=d.window,
            frequency_match=d.frequency_match,
            absolute_tolerance=d.absolute_tolerance_m,
        )

    # -- loading and campaign bookkeeping ---------------------------------------------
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
        if campaign is not None:
            self._adopt_campaign(campaign)
            rows = await asyncio.to_thread(self._ledger.trial_rows, name)
            self._books.replay_guard(
                self.guard, [r for r in rows if r["campaign_id"] == campaign.id]
            )
        elif self.campaign is not None:
            self.forget_campaign()  # it was finished (or closed) by a commit we did not see

    def _adopt_campaign(self, campaign: CampaignRecord) -> None:
        self.campaign = campaign
        self._settings = CampaignSettings.model_validate_json(campaign.settings_json)
        self._plan = Campaign(self._settings)
        self.trial_index = campaign.next_trial_index

    async def prepare_campaign(self, clear_fault: bool) -> None:
        """Before ``run``: open a new campaign unless an unfinished one continues.

        Memory is first re-read from the ledger: a task cancelled while its trial was being
        committed (the worker thread finishes the transaction regardless) must not make the
        next run repeat a trial the ledger already holds.
        """
        await self.load()
        if clear_fault and self._session is not None:
            with contextlib.suppress(*BOARD_FAULTS):
                await bounded(self._session.clear_fault(), PROBE_TIMEOUT_S, "clear fault")
        if self.campaign is None:
            record = await asyncio.to_thread(
                self._ledger.start_campaign,
                self.config.name,
                self._settings.trials,
                self._settings.model_dump_json(),
            )
            self._adopt_campaign(record)
            self.guard.reset()
        await self.mark_campaign("running", None)

    async def mark_campaign(self, status: str, reason: str | None) -> None:
        if self.campaign is not None:
            await asyncio.to_thread(
                self._ledger.set_campaign_status, self.campaign.id, status, reason
            )

    def forget_campaign(self) -> None:
        self.campaign = None
        self.trial_index = 0
        self._settings = self.config.campaign
        self._plan = Campaign(self._settings)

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
            self.learning.set_learning_gain(params.learning_gain)
        if update:
            self._settings = settings
            self._plan = Campaign(settings)
            if self.campaign is not None:
                await asyncio.to_thread(
                    self._ledger.update_campaign_settings,
                    self.campaign.id,
                    settings.model_dump_json(),
                )

    # -- pausing ----------------------------------------------------------------------
    def request_pause(self, reason: str) -> None:
        self._pause_reason = reason

    def resume(self) -> bool:
        """Let a paused campaign continue; False when it is not waiting for a resume."""
        if not self._waiting_for_resume:
            return False
        self._resume_event.set()
        # Leave PAUSED at once (the task wakes a moment later): CONNECTING is the state
        # in which the axis makes sure of its board before the next upload or trial.
        self._set_state(AxisState.CONNECTING, None)
        return True

    async def _pause(self, reason: str) -> None:
        self._pause_reason = None
        self._resume_event.clear()
        self._live.step_frequency_hz = 0.0
        await self.mark_campaign("paused", reason)
        self._set_state(AxisState.PAUSED, reason)
        self._waiting_for_resume = True
        try:
            await self._resume_event.wait()
        finally:
            self._waiting_for_resume = False
        await self.mark_campaign("running", None)

    # -- board ------------------------------------------------------------------------
    async def _ensure_session(self) -> BoardSession:
        if self._session is None:
            self._set_state(AxisState.CONNECTING, None)
            self._session = await bounded(self._open(self.config), CONNECT_TIMEOUT_S, "connect")
            self._enabled = False
            self._board_crc = None
        return self._session

    async def halt_board(self, timeout_s: float) -> None:
        """Best effort: f_alpha to 0, stop, disable. Errors are logged, not raised."""
        await self._bring_to_rest(
            timeout_s, "halt incomplete", lambda board: board.stop(), lambda board: board.disable()
        )

    async def estop_board(self, timeout_s: float) -> None:
        """Best effort: f_alpha to 0, then the board's emergency stop."""
        await self._bring_to_rest(timeout_s, "e-stop not acknowledged", lambda board: board.estop())

    async def _bring_to_rest(
        self,
        timeout_s: float,
        failure: str,
        *commands: Callable[[BoardSession], Awaitable[None]],
    ) -> None:
        session = self._session
        self._live.step_frequency_hz = 0.0
        if session is None:
            return
        try:
            session.set_step_frequency(0.0)
            for command in commands:
                await bounded(command(session), timeout_s, failure)
        except BOARD_FAULTS as exc:
            log.warning("axis=%s %s: %s", self.config.name, failure, exc)
        self._enabled = False

    async def close_session(self) -> None:
        session, self._session = self._session, None
        self._enabled = False
        self._board_crc = None
        if session is not None:
            try:
                await session.close()
            except BOARD_FAULTS as exc:
                log.warning("axis=%s close: %s", self.config.name, exc)

    async def _ensure_tables(self, session: BoardSession) -> bool:
        """Upload and activate the current tables unless the board already runs them."""
        tables = self.learning.tables
        crc = tables.crc32()
        if crc == self._board_crc:
            return True
        self._set_state(AxisState.UPLOADING, None)
        session.set_step_frequency(0.0)
        try:
            bank = await session.upload_tables(tables.to_dac_codes())
            await session.activate_bank(bank)
        except UploadRejected as exc:
            await self._pause(f"upload rejected by the board ({exc}); the previous tables stay")
            return False
        self._board_crc = crc
        await self._books.record_upload(crc, bank)
        return True

    # -- the campaign -----------------------------------------------------------------
    async def run(self) -> bool:
        """Run the remaining trials; True when the campaign finished."""
        while True:
            try:
                await self._run_trials()
            except BOARD_FAULTS as exc:
                await self._fault_and_recover(exc)
                continue
            await self.halt_board(HALT_TIMEOUT_S)
            self.forget_campaign()
            return True

    async def _run_trials(self) -> None:
        assert self.campaign is not None
        while self.trial_index < self.campaign.trial_count:
            session = await self._ensure_session()
            if self._pause_reason is not None:
                await self._pause(self._pause_reason)
                continue
            if not await self._ensure_tables(session):
                continue
            plan = self._plan.plan(self.trial_index)
            started = time.time()
            data = await self._run_trial(session, plan)
            self._set_state(AxisState.LEARNING, None)
            result = await self._books.learn_and_record(
                self.campaign, plan, data, self.guard, started
            )
            self.trial_index += 1
            self._live.trial_progress = 0.0
            if result.divergence_reason is not None:
                self.guard.reset()
                self.request_pause(result.divergence_reason)
            if self._settings.settle_s > 0.0 and self.trial_index < self.campaign.trial_count:
                await asyncio.sleep(self._settings.settle_s)

    async def _run_trial(self, session: BoardSession, plan: TrialPlan) -> TrialData:
        self._set_state(AxisState.RUNNING, None)
        recorder = TrialRecorder(plan.cycles, block_size=session.telemetry_block_size)
        profile = plan.profile
        run_in_s = 1.0 / profile.initial_hz  # at most one cycle to the first boundary
        deadline_s = 2.0 * (profile.duration_s + run_in_s) + TRIAL_SLACK_S
        loop = asyncio.get_running_loop()
        session.set_step_frequency(profile.initial_hz)
        self._live.step_frequency_hz = profile.initial_hz
        if not self._enabled:
            await session.enable()
            self._enabled = True
        profile_t0: float | None = None
        publisher = TelemetryPublisher(
            self.config.name,
            self.config.metres_per_count,
            self.learning.step_size,
            self._decimation,
            self._live,
            self._observer,
            recorder,
        )
        stream = session.telemetry()
        try:
            async with asyncio.timeout(deadline_s):
                async for chunk in stream:
                    done = recorder.feed(
                        chunk.time_s, chunk.alpha, chunk.counts, seq=chunk.seq, lost=chunk.lost
                    )
                    now = loop.time()
                    if recorder.started:
                        if profile_t0 is None:
                            profile_t0 = now
                        frequency = float(profile.frequency_at(now - profile_t0))
                        session.set_step_frequency(frequency)
                        self._live.step_frequency_hz = frequency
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
                session.set_step_frequency(0.0)
            self._live.step_frequency_hz = 0.0
        return recorder.result()

    async def _fault_and_recover(self, exc: BaseException) -> None:
        reason = f"board fault: {type(exc).__name__}: {exc}"
        log.warning("axis=%s %s", self.config.name, reason)
        self._set_state(AxisState.FAULT, reason)
        await self.halt_board(PROBE_TIMEOUT_S)
        await self.close_session()
        await self.mark_campaign("paused", reason)
        while True:
            await asyncio.sleep(RECOVERY_FIRST_RETRY_S)
            session: BoardSession | None = None
            try:
                session = await bounded(self._open(self.config), CONNECT_TIMEOUT_S, "connect")
                await bounded(session.clear_fault(), PROBE_TIMEOUT_S, "clear fault")
            except BaseException as probe_error:
                # Close a half-opened session on every exit, cancellation included.
                if session is not None:
                    with contextlib.suppress(*BOARD_FAULTS):
                        await session.close()
                if not isinstance(probe_error, BOARD_FAULTS):
                    raise
                log.debug("axis=%s board still away: %s", self.config.name, probe_error)
                continue
            break
        self._session, self._enabled, self._board_crc = session, False, None
        await self._pause(f"board back after {reason}; resume to continue")
