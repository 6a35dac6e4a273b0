"""One actuator axis: the lifecycle state machine and its operator commands.

The campaign itself (connect, upload, trial, learn, record, recover) runs in one task
owned by the axis (``service.axis_loop.CampaignRunner``); the commands here check the
state, then steer that task: ``pause`` takes effect after the current trial has been
learned from and recorded, ``stop``/``abort``/``estop`` cancel it and halt the board.
Every transition goes through ``_set_state`` so observers see each one.
"""

from __future__ import annotations

import asyncio
import contextlib
import logging
import time
from collections.abc import Awaitable, Callable

from piezo_ilc.service.api.models import AxisState, HistoryEntry, SetParams, StatusPayload
from piezo_ilc.service.axis.board import BoardSession
from piezo_ilc.service.axis.live import LiveValues
from piezo_ilc.service.axis.runner import CampaignRunner
from piezo_ilc.service.config import ActuatorConfig
from piezo_ilc.service.errors import CommandRejected, LedgerError
from piezo_ilc.service.learning_worker import LearningWorker, WorkerKind
from piezo_ilc.service.ledger import Ledger
from piezo_ilc.service.observer import DaemonObserver
from piezo_ilc.service.timeouts import ESTOP_TIMEOUT_S, HALT_TIMEOUT_S

log = logging.getLogger("piezo_ilc.axis")


_ACTIVE = frozenset(
    {AxisState.CONNECTING, AxisState.UPLOADING, AxisState.RUNNING, AxisState.LEARNING}
)


SessionOpener = Callable[[ActuatorConfig], Awaitable[BoardSession]]


class Axis:
    """One actuator: its learning state, campaign task and board session."""

    def __init__(
        self,
        config: ActuatorConfig,
        ledger: Ledger,
        open_session: SessionOpener,
        observer: DaemonObserver,
        telemetry_decimation: int = 100,
        worker: LearningWorker | None = None,
    ) -> None:
        self.config = config
        self.name = config.name
        self._ledger = ledger
        self._observer = observer
        self._state = AxisState.IDLE
        self._reason: str | None = None
        self._faults: list[str] = []
        self.live = LiveValues()
        self._runner = CampaignRunner(
            config=config,
            ledger=ledger,
            open_session=open_session,
            observer=observer,
            set_state=self._set_state,
            live=self.live,
            telemetry_decimation=telemetry_decimation,
            # without a daemon-owned worker, learn in the loop's thread pool
            worker=worker if worker is not None else LearningWorker(WorkerKind.THREAD),
        )
        self._task: asyncio.Task[None] | None = None
        self._command_lock = asyncio.Lock()
        self._closed = False

    # -- state ------------------------------------------------------------------------
    @property
    def state(self) -> AxisState:
        return self._state

    @property
    def reason(self) -> str | None:
        return self._reason

    def _set_state(self, state: AxisState, reason: str | None = None) -> None:
        if state is AxisState.FAULT and reason:
            self._faults = [reason]
        elif state is not AxisState.FAULT:
            self._faults = []
        changed = (state, reason) != (self._state, self._reason)
        self._state, self._reason = state, reason
        if changed:
            log.info("axis=%s state=%s reason=%s", self.name, state.value, reason or "-")
            self._observer.on_status(self.status())

    def status(self) -> StatusPayload:
        """The axis's current status payload."""
        runner = self._runner
        campaign = runner.campaign
        return StatusPayload(
            actuator=self.name,
            state=self._state,
            campaign_id=None if campaign is None else campaign.id,
            trial_index=None if campaign is None else runner.trial_index,
            trial_count=None if campaign is None else campaign.trial_count,
            trial_progress=self.live.trial_progress,
            iteration=runner.iteration,
            step_frequency_hz=self.live.step_frequency_hz,
            alpha_rad=self.live.alpha_rad,
            position_m=self.live.position_m,
            faults=[*self._faults, *(f"board: {name}" for name in runner.board_faults())],
            reason=self._reason,
            time_unix_s=time.time(),
        )

    def history(self, limit: int = 100) -> list[HistoryEntry]:
        """The newest ``limit`` trials of this axis from the ledger, oldest first."""
        if limit < 1:
            raise CommandRejected(f"history limit must be >= 1, got {limit}")
        return self._ledger.history(self.name, limit)

    @property
    def task_running(self) -> bool:
        return self._task is not None and not self._task.done()

    # -- lifecycle --------------------------------------------------------------------
    async def load(self) -> None:
        """Read the last committed learned state and any unfinished campaign."""
        await self._runner.load()

    def _reject(self, command: str, allowed: str) -> CommandRejected:
        return CommandRejected(
            f"{command} is not allowed while {self.name} is {self._state.value}; {allowed}"
        )

    async def start(self) -> None:
        """Start a campaign, or continue the unfinished one (after stop, fault or restart)."""
        async with self._command_lock:
            if self._closed:
                raise CommandRejected(f"{self.name} is shut down")
            if self.task_running:
                raise self._reject("start", "it is already running (use resume when paused)")
            if self._state not in (AxisState.IDLE, AxisState.STOPPED, AxisState.FAULT):
                raise self._reject("start", "allowed when idle, stopped or faulted")
            await self._runner.prepare_campaign(clear_fault=self._state is AxisState.FAULT)
            self._set_state(AxisState.CONNECTING)
            self._task = asyncio.create_task(self._run(), name=f"axis-{self.name}")

    async def _run(self) -> None:
        try:
            finished = await self._runner.run()
        except asyncio.CancelledError:
            raise
        except LedgerError as exc:  # disk full, file removed: nothing more can be recorded
            log.error("axis=%s ledger failed: %s", self.name, exc)
            await self._runner.halt_board(HALT_TIMEOUT_S)
            self._set_state(AxisState.FAULT, f"ledger error: {exc}")
            return
        except Exception as exc:  # an internal bug: stop motion, report, keep the ledger
            log.exception("axis=%s campaign task failed", self.name)
            await self._runner.halt_board(HALT_TIMEOUT_S)
            self._set_state(AxisState.FAULT, f"internal error: {type(exc).__name__}: {exc}")
            return
        if finished:
            self._set_state(AxisState.IDLE, "campaign finished")

    async def _cancel_task(self) -> None:
        task, self._task = self._task, None
        if task is None or task.done():
            return
        task.cancel()
        with contextlib.suppress(asyncio.CancelledError):
            await task
        # The caller's own cancellation must still propagate.
        current = asyncio.current_task()
        if current is not None and current.cancelling():
            raise asyncio.CancelledError

    async def pause(self) -> None:
        """Pause after the current trial has been learned from and recorded."""
        async with self._command_lock:
            if not (self.task_running and self._state in _ACTIVE):
                raise self._reject("pause", "allowed while a campaign is running")
            self._runner.request_pause("paused by operator")

    async def resume(self) -> None:
        """Continue a paused campaign."""
        async with self._command_lock:
            if self._state is not AxisState.PAUSED or not self.task_running:
                raise self._reject("resume", "allowed when paused")
            if not self._runner.resume():
                raise CommandRejected(
                    f"{self.name} cannot resume yet: {self._reason or 'board not available'}"
                )

    async def stop(self) -> None:
        """Stop now: discard the running trial, halt the board; start continues later."""
        async with self._command_lock:
            if not self.task_running:
                raise self._reject("stop", "nothing is running")
            await self._cancel_task()
            await self._runner.halt_board(HALT_TIMEOUT_S)
            await self._runner.mark_campaign("paused", "stopped by operator")
            self._set_state(AxisState.STOPPED, "stopped by operator")

    async def abort(self) -> None:
        """Abandon the campaign: discard the running trial, halt, mark it aborted."""
        async with self._command_lock:
            if self._runner.campaign is None and not self.task_running:
                raise self._reject("abort", "there is no campaign to abort")
            await self._cancel_task()
            await self._runner.halt_board(HALT_TIMEOUT_S)
            await self._runner.mark_campaign("aborted", "aborted by operator")
            self._runner.forget_campaign()
            self._set_state(AxisState.IDLE, "campaign aborted by operator")

    async def estop(self) -> None:
        """Emergency stop: the board first, then the task; always accepted."""
        async with self._command_lock:
            await self._runner.estop_board(ESTOP_TIMEOUT_S)
            await self._cancel_task()
            self._set_state(AxisState.FAULT, "emergency stop by operator")

    async def set_params(self, params: SetParams) -> None:
        """Change gain, trial length or frequencies; applies from the next trial."""
        async with self._command_lock:
            if self._closed:
                raise CommandRejected(f"{self.name} is shut down")
            try:
                await self._runner.apply_params(params)
            except ValueError as exc:
                raise CommandRejected(f"set refused: {exc}") from exc
            self._observer.on_status(self.status())

    async def shutdown(self, reason: str = "daemon shutting down") -> None:
        """Cancel the campaign task, halt the board, close the session (idempotent)."""
        async with self._command_lock:
            if self._closed:
                return
            self._closed = True
            was_running = self.task_running
            await self._cancel_task()
            await self._runner.halt_board(HALT_TIMEOUT_S)
            await self._runner.close_session()
            if was_running:
                self._set_state(AxisState.STOPPED, reason)
