"""One actuator axis: the owner of its lifecycle state, and its operator commands.

The axis is the only writer of its state: commands are checked against the rule table
(``service.axis.rules.COMMAND_RULES``), and what its runners do comes in as events
(``RunnerEvents`` of the campaign, ``OperationEvents`` of the operation), each
transition checked against ``TRANSITIONS``. One task at a time, owned by the axis, runs
either the campaign (connect, upload, trial, learn, record, recover) or the operation
(move, jog, hold; learning from the motion); ``pause`` takes effect after the current
trial has been learned from and recorded, ``stop``/``abort``/``estop`` cancel the task
and bring the board to rest.
"""

from __future__ import annotations

import asyncio
import contextlib
import logging
import math
import time
from collections.abc import AsyncIterator, Awaitable, Callable, Coroutine
from typing import Any

from pydantic import ValidationError

from piezo_ilc.service.api.models import (
    MIN_MOTION_STEP_FREQUENCY_HZ,
    AxisState,
    CommandName,
    HistoryEntry,
    JogParams,
    MoveParams,
    SetParams,
    StatusPayload,
)
from piezo_ilc.service.axis.board import BOARD_FAULTS, AxisBoard, BoardSession
from piezo_ilc.service.axis.books import TrialBooks
from piezo_ilc.service.axis.campaign import travel_problem
from piezo_ilc.service.axis.frames import PositionFrame, UserZero
from piezo_ilc.service.axis.learning import LearningLink
from piezo_ilc.service.axis.live import LiveValues
from piezo_ilc.service.axis.motion import Goal, MotionMode
from piezo_ilc.service.axis.operation import OperationRunner
from piezo_ilc.service.axis.recovery import RecoveryPolicy
from piezo_ilc.service.axis.rules import (
    OPERATING,
    AxisFacts,
    check_command,
    transition_allowed,
)
from piezo_ilc.service.axis.runner import (
    CampaignProgress,
    CampaignRunner,
    CampaignTiming,
    Phase,
)
from piezo_ilc.service.axis.tasks import cancel_and_wait, spawn
from piezo_ilc.service.config import ActuatorConfig
from piezo_ilc.service.config_files import describe_validation_error
from piezo_ilc.service.errors import CommandRejected, InvalidTransition, LedgerError
from piezo_ilc.service.learning_worker import LearningWorker, WorkerKind
from piezo_ilc.service.ledger import CampaignStatus, Ledger
from piezo_ilc.service.observer import DaemonObserver
from piezo_ilc.service.timeouts import ESTOP_TIMEOUT_S, HALT_TIMEOUT_S

log = logging.getLogger(__name__)

SessionOpener = Callable[[ActuatorConfig], Awaitable[BoardSession]]
# Puts the ESTOP frame of an actuator's board on its bus without a session (BOARD_FAULTS)
EStopSender = Callable[[ActuatorConfig], None]

# Commands that may wait for the one before them to finish; more are refused at once, so
# a flood of commands (any peer can send them) never builds a queue in front of anything.
MAX_WAITING_COMMANDS = 8
TWO_PI = 2.0 * math.pi
AXIS_ESTOP_FAULT = "e-stop latched (the axis's; clear_fault releases it)"


class _RunnerEvents:
    """The runner's view of its axis: events in, state changes done by the axis."""

    def __init__(self, axis: Axis) -> None:
        self._axis = axis

    def phase(self, phase: Phase) -> None:
        self._axis._enter(AxisState(phase.value))

    def paused(self, reason: str) -> None:
        self._axis._enter(AxisState.PAUSED, reason)

    def faulted(self, reason: str) -> None:
        self._axis._enter(AxisState.FAULT, reason)

    def progressed(self, progress: CampaignProgress) -> None:
        self._axis._progress = progress


class _OperationEvents:
    """The operation's view of its axis."""

    def __init__(self, axis: Axis) -> None:
        self._axis = axis

    def mode(self, mode: MotionMode) -> None:
        self._axis._enter(AxisState(mode.value))

    def faulted(self, reason: str) -> None:
        self._axis._enter(AxisState.FAULT, reason)

    def changed(self) -> None:
        self._axis._observer.on_status(self._axis.status())


class Axis:
    """One actuator: its lifecycle state, campaign task and board."""

    def __init__(
        self,
        config: ActuatorConfig,
        ledger: Ledger,
        open_session: SessionOpener,
        observer: DaemonObserver,
        telemetry_decimation: int = 100,
        worker: LearningWorker | None = None,
        recovery: RecoveryPolicy | None = None,
        send_estop: EStopSender | None = None,
    ) -> None:
        self.config = config
        self.name = config.name
        self._ledger = ledger
        self._observer = observer
        self._state = AxisState.IDLE
        self._reason: str | None = None
        self._faults: list[str] = []
        self._progress = CampaignProgress(None, None, None, 0)
        self.live = LiveValues()
        self.board = AxisBoard(
            config.name,
            lambda: open_session(config),
            None if send_estop is None else lambda: send_estop(config),
        )
        # Set the moment an e-stop arrives, cleared only by clear_fault: motion is refused
        # before the board's heartbeat (up to 50 ms later, or never without a session) says so.
        self._estop_latched = False
        self.learning = LearningLink(config.learning)
        # without a daemon-owned worker, learn in the loop's thread pool
        books = TrialBooks(config, ledger, observer, self.learning,
                           worker if worker is not None else LearningWorker(WorkerKind.THREAD))
        books.interruption = self.board.interruption_between
        self._runner = CampaignRunner(
            config=config,
            ledger=ledger,
            board=self.board,
            events=_RunnerEvents(self),
            observer=observer,
            live=self.live,
            telemetry_decimation=telemetry_decimation,
            learning=self.learning,
            books=books,
            recovery=recovery,
        )
        self.operation = OperationRunner(
            config=config,
            ledger=ledger,
            board=self.board,
            events=_OperationEvents(self),
            observer=observer,
            live=self.live,
            learning=self.learning,
            books=books,
            telemetry_decimation=telemetry_decimation,
        )
        # machine frame and user zero (service/axis/frames.py); the encoder is read with
        # every new session's first heartbeat
        self.frame = PositionFrame(config.metres_per_count)
        self.operation.frame = self.frame
        self.board.on_adopt = self._board_read
        # (session, the board restarts it had seen) at the last read of the encoder
        self._restarts_seen: tuple[BoardSession, int] | None = None
        self._task: asyncio.Task[None] | None = None
        self._operating = False  # the task is the operation's
        self._command_lock = asyncio.Lock()
        self._waiting_commands = 0
        self._closed = False

    # -- state ----------------------------------------------------------------------------
    @property
    def state(self) -> AxisState:
        return self._state

    @property
    def reason(self) -> str | None:
        return self._reason

    @property
    def campaign_timing(self) -> CampaignTiming:
        """Where the wall time of the latest campaign run went (recorded, between trials)."""
        return self._runner.timing

    @property
    def campaign_turned_trials(self) -> int:
        """Campaign trials walked the other way than planned (at the travel's edge)."""
        return self._runner.turned_trials

    @property
    def task_running(self) -> bool:
        return self._task is not None and not self._task.done()

    def _facts(self) -> AxisFacts:
        return AxisFacts(
            state=self._state,
            task_running=self.task_running,
            has_campaign=self._runner.has_campaign,
            shut_down=self._closed,
            operating=self._operating and self.task_running,
            estop_latched=self.estop_latched,
        )

    @property
    def estop_latched(self) -> bool:
        """The axis's own e-stop latch or the board's (its latest heartbeat)."""
        return self._estop_latched or self.board.estop_latched()

    def _enter(self, state: AxisState, reason: str | None = None) -> None:
        """The one place the state changes (checked against the transition table)."""
        if not transition_allowed(self._state, state):
            raise InvalidTransition(
                f"{self.name}: {self._state.value} -> {state.value} is not a transition"
            )
        if state is AxisState.FAULT and reason:
            self._faults = [reason]
        elif state is not AxisState.FAULT:
            self._faults = []
        changed = (state, reason) != (self._state, self._reason)
        self._state, self._reason = state, reason
        if changed:
            log.info(
                "state changed", extra={"axis": self.name, "state": state.value, "reason": reason}
            )
            self._observer.on_status(self.status())

    def status(self) -> StatusPayload:
        """The axis's current status payload."""
        progress = self._progress
        operating = self._state in OPERATING
        reason = self._reason
        if reason is None and operating:
            reason = self.operation.motion_note or self.operation.learning_note
        return StatusPayload(
            actuator=self.name,
            state=self._state,
            campaign_id=progress.campaign_id,
            trial_index=progress.trial_index,
            trial_count=progress.trial_count,
            trial_progress=self.live.trial_progress,
            iteration=self.learning.iteration,
            step_frequency_hz=self.board.commanded_hz,
            alpha_rad=self.live.alpha_rad,
            position_m=self.live.position_m,
            machine_position_m=self.live.machine_position_m,
            min_position_m=(self.frame.user_m(self.config.operation.min_position_m)
                            if self.frame.known else None),
            max_position_m=(self.frame.user_m(self.config.operation.max_position_m)
                            if self.frame.known else None),
            target_position_m=(self.frame.user_m(self.live.target_position_m)
                               if operating and self.live.target_position_m is not None
                               else None),
            in_position=self.live.in_position and operating,
            faults=[
                *self._faults,
                *([AXIS_ESTOP_FAULT] if self._estop_latched else []),
                *(f"board: {name}" for name in self.board.faults()),
            ],
            reason=reason,
            time_unix_s=time.time(),
        )

    def history(self, limit: int = 100) -> list[HistoryEntry]:
        """The newest ``limit`` trials of this axis from the ledger, oldest first."""
        if limit < 1:
            raise CommandRejected(f"history limit must be >= 1, got {limit}")
        return self._ledger.history(self.name, limit)

    # -- lifecycle ------------------------------------------------------------------------
    @contextlib.asynccontextmanager
    async def _turn(self, command: CommandName) -> AsyncIterator[None]:
        """Run ``command`` when the one before it is done; refuse it when too many wait."""
        if self._waiting_commands >= MAX_WAITING_COMMANDS:
            raise CommandRejected(
                f"{command.value} refused: {self._waiting_commands} commands for {self.name} "
                "are already waiting; try again when they are done"
            )
        self._waiting_commands += 1
        try:
            await self._command_lock.acquire()
        finally:
            self._waiting_commands -= 1
        try:
            check_command(command, self._facts(), self.name)
            yield
        finally:
            self._command_lock.release()

    async def load(self) -> None:
        """Read the last committed learned state, any unfinished campaign, the user zero."""
        await self._runner.load()
        await self.operation.load()
        text = await asyncio.to_thread(self.operation.ledger.user_zero, self.name)
        self.frame.zero = None if text is None else UserZero.from_text(text)
        self._sync_frame()

    def _board_read(self, session: BoardSession) -> None:
        """A new session's first heartbeat, or a command's look at the latest: the encoder
        read, the frame checked against it (and against the restarts the session saw)."""
        read = session.heartbeat_position()
        if read is not None:
            restarts = session.board_restarts()
            last = self._restarts_seen
            restarted = last is not None and last[0] is session and restarts > last[1]
            self._restarts_seen = (session, restarts)
            # void stays void until `zero`: a restart is not undone by the clock running on
            if self.frame.known or self.frame.void_reason is None:
                self.frame.board_read(read[0], restarted=restarted)
            self._sync_frame()
            self.live.machine_position_m = read[1] * self.config.metres_per_count
            self.live.position_m = (self.frame.user_m(self.live.machine_position_m)
                                    if self.frame.known else None)

    def _sync_frame(self) -> None:
        self.live.offset_m, self.live.frame_known = self.frame.offset_m, self.frame.known
        if not self.frame.known:
            self.live.position_m = None

    async def _known_frame(self, command: str) -> None:
        """Read the board's encoder if no session has yet; refuse when the position is
        not known (CommandRejected with the reason)."""
        session = self.board.session
        if session is None:
            try:
                await self.board.connect()  # reads the encoder (on_adopt)
            except BOARD_FAULTS as exc:
                raise CommandRejected(
                    f"{command} refused: the board's encoder cannot be read "
                    f"({type(exc).__name__}: {exc})") from exc
        else:
            self._board_read(session)  # a board that restarted since: the zero is void
        reason = self.frame.unknown_reason()
        if reason is not None:
            raise CommandRejected(f"{command} refused: {reason}")

    async def start(self) -> None:
        """Start a campaign, or continue the unfinished one (after stop, fault or restart)."""
        async with self._turn(CommandName.START):
            await self._runner.prepare_campaign()
            await self._check_travel()
            # an e-stop may have come in while the campaign was prepared (it waits for the
            # lock, not for us): nothing is awaited between this check and the spawn
            check_command(CommandName.START, self._facts(), self.name)
            self._enter(AxisState.CONNECTING)
            self._spawn(self._run(), operating=False)

    async def _check_travel(self) -> None:
        """A campaign must fit in the soft limits from where the mover is (machine frame):
        refused with the reason otherwise. A board that cannot be read yet is the
        campaign's to connect to (its recovery handles a board away); the check then waits
        for the next start."""
        if self.board.session is None:
            with contextlib.suppress(*BOARD_FAULTS):
                await self.board.connect()
        machine = self.live.machine_position_m
        if machine is None:
            return
        operation = self.config.operation
        progress = self._runner.next_trial_index
        problem = travel_problem(self._runner.campaign_settings, machine,
                                 self.learning.step_size,
                                 operation.min_position_m, operation.max_position_m,
                                 first_trial=progress)
        if problem is not None:
            raise CommandRejected(f"start refused: {problem}")

    def _spawn(self, work: Coroutine[Any, Any, None], operating: bool) -> None:
        self._operating = operating
        kind = "operation" if operating else "campaign"
        self._task = spawn(work, f"axis-{self.name}-{kind}", f"{self.name}: the {kind} task")

    async def _run(self) -> None:
        if await self._guarded(self._runner.run(), "campaign task failed"):
            self._enter(AxisState.IDLE, "campaign finished")

    async def _operate(self) -> None:
        await self._guarded(self.operation.run(), "operation task failed")

    async def _guarded(self, work: Coroutine[Any, Any, bool | None], what: str) -> bool:
        """Run a task's work; a failure halts the board and faults the axis with the
        reason. True when the work returned True."""
        try:
            return bool(await work)
        except asyncio.CancelledError:
            raise
        except LedgerError as exc:  # disk full, file removed: nothing more can be recorded
            log.error("ledger failed", extra={"axis": self.name, "error": str(exc)})
            reason = f"ledger error: {exc}"
        except BOARD_FAULTS as exc:  # the campaign recovers on its own; the operation not
            log.warning("board fault", extra={"axis": self.name, "error": str(exc)})
            await self.board.halt(HALT_TIMEOUT_S)
            if not self.board.estop_latched():  # a session that failed: the next command
                await self.board.close()  # opens a new one (a latched e-stop stays seen)
            self._enter(AxisState.FAULT, f"board fault: {type(exc).__name__}: {exc}")
            return False
        except Exception as exc:  # an internal bug: stop motion, report, keep the ledger
            log.exception(what, extra={"axis": self.name})
            reason = f"internal error: {type(exc).__name__}: {exc}"
        await self.board.halt(HALT_TIMEOUT_S)
        self._enter(AxisState.FAULT, reason)
        return False

    # -- operation ------------------------------------------------------------------------
    async def move(self, params: MoveParams) -> None:
        """Walk to ``params.position_m`` on a planned trajectory, then hold it."""
        async with self._turn(CommandName.MOVE):
            await self._known_frame("move")
            target = self.frame.machine_m(params.position_m)  # limits are machine-frame
            reason = self.operation.refusal(target, params.max_step_frequency_hz)
            if reason is not None:
                if self.frame.offset_m != 0.0:
                    low, high = (self.frame.user_m(v) for v in (
                        self.config.operation.min_position_m,
                        self.config.operation.max_position_m))
                    reason += (f" (the machine frame's limits; in yours, after zero: "
                               f"[{low:.9g}, {high:.9g}] m, the target {params.position_m:.9g} m)")
                raise CommandRejected(f"move refused: {reason}")
            goal = Goal(MotionMode.MOVING, target, params.max_step_frequency_hz)
            self._command_motion(CommandName.MOVE, goal, AxisState.MOVING)

    async def jog(self, params: JogParams) -> None:
        """Walk at ``params.velocity_m_per_s`` until hold, stop or the soft limit ahead."""
        async with self._turn(CommandName.JOG):
            await self._known_frame("jog")
            kappa = self.operation.controller.map.kappa
            hz = abs(params.velocity_m_per_s) / (TWO_PI * kappa)
            if not hz >= MIN_MOTION_STEP_FREQUENCY_HZ:  # NaN-safe: a NaN is refused too
                raise CommandRejected(
                    f"jog refused: {params.velocity_m_per_s:g} m/s is f_alpha {hz:.4g} Hz, "
                    f"below the {MIN_MOTION_STEP_FREQUENCY_HZ:g} Hz a jog walks at least "
                    f"(κ = {kappa:.4g} m/rad)"
                )
            try:
                goal = self.operation.controller.jog_goal(params.velocity_m_per_s)
            except ValueError as exc:
                raise CommandRejected(f"jog refused: {exc}") from exc
            self._command_motion(CommandName.JOG, goal, AxisState.JOGGING)

    async def hold(self) -> None:
        """Hold the position (a move or jog brakes to rest first)."""
        async with self._turn(CommandName.HOLD):
            self._command_motion(CommandName.HOLD, Goal(MotionMode.HOLDING), AxisState.HOLDING)

    def _command_motion(self, command: CommandName, goal: Goal, state: AxisState) -> None:
        # _turn checked the rules already; checked again right here, with nothing awaited
        # before the goal is handed over, so no e-stop can slip in between
        check_command(command, self._facts(), self.name)
        self.operation.command(goal)
        if not self.task_running:
            self._spawn(self._operate(), operating=True)
        self._enter(state)

    async def zero(self) -> None:
        """Make the current position the zero of the position reference."""
        async with self._turn(CommandName.ZERO):
            try:
                await self.operation.zero()
            except BOARD_FAULTS as exc:
                raise CommandRejected(f"zero failed: {type(exc).__name__}: {exc}") from exc
            self._observer.on_status(self.status())

    async def _cancel_task(self) -> None:
        task, self._task = self._task, None
        await cancel_and_wait(task)

    async def pause(self) -> None:
        """Pause after the current trial has been learned from and recorded."""
        async with self._turn(CommandName.PAUSE):
            self._runner.request_pause("paused by operator")

    async def resume(self) -> None:
        """Continue a paused campaign."""
        async with self._turn(CommandName.RESUME):
            if not self._runner.resume():
                raise CommandRejected(
                    f"{self.name} cannot resume yet: {self._reason or 'board not available'}"
                )

    async def stop(self) -> None:
        """Stop now: discard the running trial, halt the board; start continues later."""
        async with self._turn(CommandName.STOP):
            await self._cancel_task()
            await self.board.halt(HALT_TIMEOUT_S)
            await self._runner.mark_campaign(CampaignStatus.PAUSED, "stopped by operator")
            self._enter(AxisState.STOPPED, "stopped by operator")

    async def abort(self) -> None:
        """Abandon the campaign: discard the running trial, halt, mark it aborted."""
        async with self._turn(CommandName.ABORT):
            await self._cancel_task()
            await self.board.halt(HALT_TIMEOUT_S)
            await self._runner.mark_campaign(CampaignStatus.ABORTED, "aborted by operator")
            self._runner.forget_campaign()
            self._enter(AxisState.IDLE, "campaign aborted by operator")

    def estop_frame_now(self) -> None:
        """The ESTOP frame on the bus now, from any thread: the operator surface calls it
        on the thread that received the query, ahead of the loop (``estop`` follows there:
        latch, task, acknowledgement, state)."""
        self.board.estop_frame_now()

    async def estop(self) -> None:
        """Emergency stop, always accepted: the ESTOP frame goes out before anything else
        (no lock, no queue of commands in front of it), the campaign task is cancelled at
        once; then, in turn with other commands, the acknowledgement and the state."""
        check_command(CommandName.ESTOP, self._facts(), self.name)
        self._estop_latched = True  # before anything else: the next command sees it
        self.board.estop_now()
        if self._task is not None:
            self._task.cancel()
        async with self._command_lock:  # not counted: an e-stop is never refused
            await self._cancel_task()
            await self.board.estop(ESTOP_TIMEOUT_S)
            self._enter(AxisState.FAULT, "emergency stop by operator")

    async def clear_fault(self) -> None:
        """Clear the fault bits latched on the board, its e-stop included (the daemon never
        does this on its own); the axis leaves FAULT for stopped (a campaign to continue)
        or idle."""
        async with self._turn(CommandName.CLEAR_FAULT):
            try:
                await self.board.clear_faults()
            except BOARD_FAULTS as exc:
                raise CommandRejected(f"clear_fault failed: {type(exc).__name__}: {exc}") from exc
            self._estop_latched = False  # the board acknowledged and no longer reports it
            after = AxisState.STOPPED if self._runner.has_campaign else AxisState.IDLE
            self._enter(after, "board faults cleared by operator")

    async def set_params(self, params: SetParams) -> None:
        """Change gain, trial length or frequencies; applies from the next trial."""
        async with self._turn(CommandName.SET):
            try:
                await self._runner.apply_params(params)
            except ValidationError as exc:  # the settings with the new value: in plain words
                problems = "; ".join(describe_validation_error(exc, "settings"))
                raise CommandRejected(f"set refused: {problems}") from exc
            except ValueError as exc:
                raise CommandRejected(f"set refused: {exc}") from exc
            if params.operation_learning is not None:
                self.operation.set_learning(params.operation_learning)
            self._observer.on_status(self.status())

    async def shutdown(self, reason: str = "daemon shutting down") -> None:
        """Cancel the campaign task, halt the board, close the session (idempotent)."""
        async with self._command_lock:
            if self._closed:
                return
            self._closed = True
            was_running = self.task_running
            await self._cancel_task()
            await self.board.halt(HALT_TIMEOUT_S)
            await self.board.close()
            if was_running:
                self._enter(AxisState.STOPPED, reason)
