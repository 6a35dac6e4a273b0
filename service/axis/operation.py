"""Operation of one axis: position the mover with the learned waveforms, keep learning.

``OperationRunner.run`` is the operation task (one per axis, owned by ``Axis``, which
hands it goals: move, jog, hold). Per telemetry batch:

1. the motion controller (``service.axis.motion``, pure) judges the batch against the
   plan the board walks; a new goal becomes a motion queued on the board whole, ``lead``
   ahead of its clock, with the position target its own loop tracks (board-timed motion:
   host latency is in no loop); a following error or a position beyond the soft limits
   halts the board and ends the task with a fault;
2. the batch goes to the window cutter (``service.axis.motion_windows``): a stretch of
   whole cycles walked in one direction, any speed profile, is handed to the update
   pipeline, which learns from it off the loop (the learning worker), judges and commits
   it like a trial (kind ``operation``), uploads the new tables to the inactive bank and,
   once the mover walks with at least ``switch_margin_cycles`` still ahead, switches the
   board to them at a cycle boundary WHILE it walks; the next window starts after the
   switch.

The runner never writes the axis's state: it reports modes and faults through
``OperationEvents``. Board failures (``BOARD_FAULTS``) leave the task: the axis halts
the board and faults with the reason.
"""

from __future__ import annotations

import asyncio
import contextlib
import logging
import math
import time
from collections import deque
from typing import Protocol

import numpy as np

from piezo_ilc.drivers.motion_feed import TimedSegment, TrackedTarget
from piezo_ilc.drivers.stream import TelemetryBatch
from piezo_ilc.service.axis.board import (
    BOARD_FAULTS,
    AxisBoard,
    BankSwitch,
    BoardSession,
    TelemetryStream,
    bounded,
)
from piezo_ilc.service.axis.books import TrialBooks, describe_window
from piezo_ilc.service.axis.divergence import DivergenceGuard
from piezo_ilc.service.axis.frames import PositionFrame
from piezo_ilc.service.axis.learning import LearningLink
from piezo_ilc.service.axis.live import LiveValues, TelemetryPublisher
from piezo_ilc.service.axis.motion import (
    TWO_PI,
    Batch,
    ControlOutput,
    Goal,
    MotionCommand,
    MotionController,
    MotionMode,
)
from piezo_ilc.service.axis.motion_windows import MotionWindows
from piezo_ilc.service.axis.switching import TableSwitcher
from piezo_ilc.service.axis.tasks import cancel_and_wait
from piezo_ilc.service.axis.window import TrialData
from piezo_ilc.service.config import ActuatorConfig, WindowDirections
from piezo_ilc.service.errors import EStopLatched, TelemetryStalled
from piezo_ilc.service.ledger import Ledger, TrialVerdict, WindowKind
from piezo_ilc.service.observer import DaemonObserver
from piezo_ilc.service.timeouts import (
    HALT_TIMEOUT_S,
    SWITCH_TIMEOUT_S,
    TELEMETRY_SILENCE_S,
)

log = logging.getLogger(__name__)

LEARNING_OFF = "refused: learning in operation is switched off"
# The divergence guard compares windows at comparable f_alpha; a window whose speed
# varied more than this (an acceleration) has no one f_alpha to compare by.
GUARDED_SPEED_RATIO = 1.2
# Below this |f_alpha| the tables do not follow f: the position loop dithers around zero
# there, and a new selection at a stand would jump the held output for nothing.
FOLLOW_MIN_HZ = 0.5
# ENABLE moves the mover a little (the clamps take hold): the loop anchors on telemetry
# taken this long after the board acknowledged it.
ENABLE_SETTLE_S = 0.02
SWITCHES_KEPT = 1000
# A stop the board makes on its own shows in its next heartbeat: a following error is
# judged after waiting this long for it (one heartbeat period and a margin).
STOP_REPORT_WAIT_S = 0.08
# After a stop of the board's own, the loop re-anchors on telemetry this close to the
# board's clock (a batch takes one board tick, 10 ms, plus the bus to arrive).
STALE_MARGIN_S = 0.03


class OperationEvents(Protocol):
    """What the operation tells its axis; the axis owns the state these change."""

    def mode(self, mode: MotionMode) -> None: ...

    def faulted(self, reason: str) -> None: ...

    def changed(self) -> None:
        """Something the status shows changed (in position, target, learning)."""
        ...


class OperationRunner:
    """Runs one axis's operation; owned by ``service.axis.Axis``."""

    def __init__(
        self,
        config: ActuatorConfig,
        ledger: Ledger,
        board: AxisBoard,
        events: OperationEvents,
        observer: DaemonObserver,
        live: LiveValues,
        learning: LearningLink,
        books: TrialBooks,
        telemetry_decimation: int,
    ) -> None:
        self.config = config
        self.settings = config.operation
        self._ledger = ledger
        self.frame = PositionFrame(config.metres_per_count)  # the axis's, set by the axis
        self._board = board
        self._events = events
        self._observer = observer
        self._live = live
        self._learning = learning
        self._books = books
        self._switcher = TableSwitcher(board, books, learning)
        self._decimation = telemetry_decimation
        self.controller = MotionController(self.settings, learning.step_size)
        self.learning_enabled = self.settings.learning
        self.learning_note: str | None = None  # why learning in operation went off
        d = config.divergence
        self.guard = DivergenceGuard(d.growth_tolerance, d.window, d.frequency_match,
                                     d.absolute_tolerance_m)
        self._window_index = 0
        self._pipeline: asyncio.Task[None] | None = None
        self._room_to_switch = asyncio.Event()
        self._switch_lock = asyncio.Lock()  # one selection at a time
        self._following: asyncio.Task[BankSwitch | None] | None = None
        self._updating = False  # a learned update waits for room to be switched in
        self.last_fault_time_s: float | None = None  # board time of the last halt's cause
        self.updates_applied = 0  # tables switched in while walking, since construction
        # where each update took over, walking (the newest: a daemon runs for months)
        self.switches: deque[BankSwitch] = deque(maxlen=SWITCHES_KEPT)
        self.planned_hz = 0.0  # f the plan runs at the latest batch
        self._stale_before_s = -math.inf  # batches ending earlier are not judged
        self.motion_note: str | None = None  # the board's latest stop of its own, in words
        self.controlled_stops = 0  # stops the board made on its own during this operation

    # -- commands (from the axis, on the loop) ------------------------------------------
    def command(self, goal: Goal) -> None:
        self.motion_note = None  # a new goal: the last stop of the board's own is history
        self.controller.command(goal)

    def refusal(self, target_m: float, max_hz: float | None) -> str | None:
        """Why a move to ``target_m`` (at most ``max_hz``) is refused (None: it is not)."""
        reason = self.controller.check_target(target_m)
        bound = self.settings.max_step_frequency_hz
        if reason is None and max_hz is not None and max_hz > bound:
            reason = (f"max_step_frequency_hz {max_hz:g} Hz is above the configured bound "
                      f"operation.max_step_frequency_hz = {bound:g} Hz")
        return reason

    def set_learning(self, enabled: bool) -> None:
        self.learning_enabled = enabled
        self.learning_note = None
        self._events.changed()

    @property
    def ledger(self) -> Ledger:
        return self._ledger

    async def load(self) -> None:
        """Continue the numbering of operation windows from the ledger."""
        rows = await asyncio.to_thread(
            self._ledger.trial_rows, self.config.name, 1, WindowKind.OPERATION
        )
        self._window_index = rows[-1].trial_index + 1 if rows else 0

    async def zero(self) -> None:
        """The user zero at the board's encoder now (at rest, between runs): stored in the
        ledger; the machine frame, the soft limits with it, never moves (no ZERO_POSITION)."""
        session = await self._board.connect()
        read = session.heartbeat_position()
        if read is None:
            raise TelemetryStalled("zero: no heartbeat from the board yet")
        zero = self.frame.set_zero(read[1], read[0])
        await asyncio.to_thread(self.ledger.set_user_zero, self.config.name, zero.to_text())
        self._live.offset_m, self._live.frame_known = self.frame.offset_m, True
        self._live.position_m = self.frame.user_m(read[1] * self.config.metres_per_count)
        self.controller.forget()
        self._live.target_position_m, self._live.in_position = None, False

    # -- the task -------------------------------------------------------------------------
    async def run(self) -> None:
        """Control the position until cancelled, or until a fault (then halted, reported)."""
        await self.load()
        session = await self._board.connect()
        if self._switcher.needed(FOLLOW_MIN_HZ):
            self._board.set_step_frequency(0.0)
            # the board stands: switched at once, to what the model runs at slow speed
            await self._switcher.install(session, FOLLOW_MIN_HZ)
        self.controller.forget()
        windows = MotionWindows(self.settings.learning_window_cycles,
                                session.telemetry_block_size)
        publisher = TelemetryPublisher(
            self.config.name, self.config.metres_per_count, self._learning.step_size,
            self._decimation, self._live, self._observer, None,
        )
        if not self._board.enabled:
            await session.enable()
            self._board.enabled = True
        # the loop anchors on telemetry taken after ENABLE (enabling moves the mover)
        enabled_at = session.board_time_now() + ENABLE_SETTLE_S
        stream = session.telemetry()
        loop = asyncio.get_running_loop()
        mode: MotionMode | None = None
        in_position = False
        seen_stops = session.controlled_stops()
        try:
            while True:
                chunk = await self._next_batch(stream, loop)
                if self._board.estop_latched():
                    raise EStopLatched("the board's e-stop is latched (from any node)")
                if chunk.time_s.size == 0 or chunk.time_s[0] < enabled_at:
                    continue  # before ENABLE took hold, or from before a stop of the board's
                if chunk.time_s[-1] < self._stale_before_s:
                    continue
                if session.controlled_stops() > seen_stops:
                    seen_stops = self._board_stopped(session)
                    continue
                out = self._control(session, chunk)
                if out is None:
                    continue
                if out.fault is not None:
                    # a stop the board made on its own shows in the next heartbeat (50 ms):
                    # the mover left its reference because of it, not a jam
                    await asyncio.sleep(STOP_REPORT_WAIT_S)
                    if session.controlled_stops() > seen_stops:
                        seen_stops = self._board_stopped(session)
                        continue
                    self.last_fault_time_s = out.fault_time_s
                    await self._halt_with(out.fault)
                    return
                if out.mode is not mode:
                    mode = out.mode
                    self._events.mode(mode)
                if out.in_position is not in_position or self._live.target_position_m != (
                    out.target_m
                ):
                    in_position = out.in_position
                    self._live.in_position, self._live.target_position_m = (
                        in_position, out.target_m)
                    self._events.changed()
                publisher.feed(chunk, loop.time())
                self._room(out)
                self._follow(session, out.step_frequency_hz)
                self._raise_pipeline_failure()
                window = windows.feed(chunk.time_s, chunk.alpha, chunk.counts, chunk.seq)
                if window is not None:
                    self._start_pipeline(session, window, windows)
        finally:
            stream.close()
            await self._stop_pipeline()
            await cancel_and_wait(self._following)
            self._following = None
            with contextlib.suppress(*BOARD_FAULTS):
                self._board.set_step_frequency(0.0)

    async def _next_batch(self, stream: TelemetryStream,
                          loop: asyncio.AbstractEventLoop) -> TelemetryBatch:
        """The next telemetry batch; TelemetryStalled after TELEMETRY_SILENCE_S without one.
        A wait the host itself overran (its loop stalled: the timer fired late) is no
        silence of the board: the batches that came meanwhile are read first."""
        while True:
            began = loop.time()
            try:
                async with asyncio.timeout(TELEMETRY_SILENCE_S):
                    return await anext(stream)
            except TimeoutError as exc:
                if loop.time() - began > 2 * TELEMETRY_SILENCE_S:
                    await asyncio.sleep(0)  # let the receiver's pending drain run
                    continue
                raise TelemetryStalled(
                    f"no telemetry for {TELEMETRY_SILENCE_S:g} s while holding the "
                    "position loop"
                ) from exc

    def _control(self, session: BoardSession, chunk: TelemetryBatch) -> ControlOutput | None:
        if chunk.alpha.size == 0:
            return None
        position = chunk.counts.astype(np.float64) * self.config.metres_per_count
        start_s = session.board_time_now() + session.lead_s
        out = self.controller.step(Batch(chunk.time_s, chunk.alpha, position), start_s)
        self.planned_hz = out.step_frequency_hz
        self._board.commanded_hz = out.step_frequency_hz  # the status shows the plan's f
        if out.motion is not None and out.fault is None:
            self._execute(session, out.motion)
        return out

    def _execute(self, session: BoardSession, motion: MotionCommand) -> None:
        """Queue ``motion`` on the board and have its loop track it onto the target."""
        s = self.settings
        metres_per_count = self.config.metres_per_count
        track = TrackedTarget(round(motion.target_m / metres_per_count),
                              round(TWO_PI * motion.kappa / metres_per_count),
                              round(s.position_gain_per_s), s.position_correction_hz)
        if motion.segments:
            session.queue_motion([TimedSegment(d, f) for d, f in motion.segments],
                                 motion.start_s, streamed=motion.streamed, track=track)
        else:
            session.set_hold(track.target_counts, track.counts_per_cycle,
                             gain_per_s=track.gain_per_s,
                             max_correction_hz=track.max_correction_hz)

    def _board_stopped(self, session: BoardSession) -> int:
        """The board stopped on its own (its queue ran dry, or the host was silent too
        long): hold where it stands, say why; the operation goes on. The stops seen."""
        what = session.last_controlled_stop()
        self.controlled_stops += 1
        self.motion_note = (f"the board stopped on its own ({what}): the host was late by "
                            f"more than the lead of {session.lead_s:g} s; holding where it "
                            "stopped, the next command walks again")
        log.warning("board stopped on its own", extra={"axis": self.config.name,
                                                       "reason": self.motion_note})
        self.controller.forget()  # re-anchored on the next batch, where the mover stands
        # batches still queued from before (the host stalled) show where it was, not is
        self._stale_before_s = session.board_time_now() - STALE_MARGIN_S
        self._events.changed()
        return session.controlled_stops()

    async def _halt_with(self, reason: str) -> None:
        """Following error or soft limit: f_α 0 is already out; stop, disable, fault."""
        log.warning("operation halted", extra={"axis": self.config.name, "reason": reason})
        await self._board.halt(HALT_TIMEOUT_S)
        self._live.in_position = False
        self._events.faulted(reason)

    def _room(self, out: ControlOutput) -> None:
        """Let a waiting switch go while the mover walks with cycles still ahead."""
        walking = out.mode is not MotionMode.HOLDING and abs(out.step_frequency_hz) > 0.0
        if walking and self.controller.remaining_cycles >= self.settings.switch_margin_cycles:
            self._room_to_switch.set()
        else:
            self._room_to_switch.clear()

    # -- learning in operation --------------------------------------------------------------
    def _start_pipeline(self, session: BoardSession, window: TrialData,
                        windows: MotionWindows) -> None:
        if self._pipeline is not None and not self._pipeline.done():  # pragma: no cover
            raise RuntimeError("a window was cut while the previous one is in the pipeline")
        self.controller.map.observe(window.alpha, window.position(self.config.metres_per_count))
        self._pipeline = asyncio.create_task(
            self._update_from(session, window, windows), name=f"axis-{self.config.name}-update"
        )

    def _raise_pipeline_failure(self) -> None:
        """An update that failed (board refused the tables, ledger error) ends the run."""
        task = self._pipeline
        if task is not None and task.done() and not task.cancelled():
            self._pipeline = None
            error = task.exception()
            if error is not None:
                raise error

    async def _stop_pipeline(self) -> None:
        task, self._pipeline = self._pipeline, None
        await cancel_and_wait(task)

    async def _update_from(self, session: BoardSession, window: TrialData,
                           windows: MotionWindows) -> None:
        """Learn from one window, commit it, and switch to its tables while walking."""
        index, self._window_index = self._window_index, self._window_index + 1
        refusal = self._refusal(window)
        profile = describe_window(window)
        steady = profile.min_hz > 0.0 and profile.max_hz / profile.min_hz <= GUARDED_SPEED_RATIO
        closed = await self._books.close_window(
            window,
            self.guard if refusal is None and steady else None,
            index,
            time.time() - window.duration_s,
            refusal=refusal,
        )
        verdict = closed.verdict
        if verdict.kind is TrialVerdict.REVERTED:
            self.guard.reset()
            self._learning_off(verdict.reason or "divergence guard")
        frequency = self.planned_hz
        if closed.committed.state_id is None or not self._switcher.needed(frequency):
            windows.resume()  # same tables: the next window starts now
            return
        # UploadRejected (a board fault) ends the run: memory holds the new state, the
        # board the old tables, so no window may be learned until they agree again (the
        # next run installs the tables at rest)
        self._updating = True
        try:
            await self._room_to_switch.wait()
            # an update goes in at a cycle boundary, where the windows of the learner start
            # (_switch_to waits for room again once the tables are uploaded)
            switch = await self._switch_to(session, self.planned_hz, at_boundary=True)
        finally:
            self._updating = False
        if switch is not None:
            self.updates_applied += 1
            self.switches.append(switch)
            log.info("tables switched while walking", extra={
                "axis": self.config.name, "iteration": self._learning.iteration,
                "alpha_rad": switch.alpha_rad})
        windows.resume()
        self._events.changed()

    # -- the tables follow f ------------------------------------------------------------------
    def _follow(self, session: BoardSession, step_frequency_hz: float) -> None:
        """Walking across a knot, the model's tables change: select the next pair at once
        (a held task; at most one at a time; not while an update waits for its room, and
        not at a crawl, where the position loop's f dithers around zero)."""
        if abs(step_frequency_hz) < FOLLOW_MIN_HZ or self._updating:
            return
        if self._following is not None and not self._following.done():
            return
        if self._following is not None:
            error = None if self._following.cancelled() else self._following.exception()
            self._following = None
            if error is not None:
                raise error
        if self._switcher.needed(step_frequency_hz):
            self._following = asyncio.create_task(
                self._switch_to(session, step_frequency_hz),
                name=f"axis-{self.config.name}-follow",
            )

    async def _switch_to(
        self, session: BoardSession, step_frequency_hz: float, at_boundary: bool = False
    ) -> BankSwitch | None:
        """The model's pair at ``step_frequency_hz``, selected at the next cycle boundary
        or at once (the latest α: a knot crossed, the tables must follow f now)."""
        async with self._switch_lock:
            if not self._switcher.needed(step_frequency_hz):
                return None
            prepared = await self._switcher.upload(session, step_frequency_hz)
            if at_boundary:
                # the upload took time: select only while the board walks with cycles still
                # ahead, so a boundary comes before the motion ends (a board at rest would
                # take the selection over at once, not at a boundary)
                await self._room_to_switch.wait()
            at_alpha = None if at_boundary else self._live.alpha_rad
            return await bounded(
                self._switcher.switch(session, prepared, at_alpha),
                SWITCH_TIMEOUT_S,
                "table switch while walking",
            )

    def _refusal(self, window: TrialData) -> str | None:
        """Why this window is recorded but not learned from (None: it is learned from)."""
        if not self.learning_enabled:
            return LEARNING_OFF
        directions = self.settings.learning_directions
        walked = WindowDirections.FORWARD if window.direction > 0 else WindowDirections.BACKWARD
        if directions is not WindowDirections.BOTH and walked is not directions:
            return (f"refused: a {walked.value} window; learning_directions = "
                    f"{directions.value}")
        return None

    def _learning_off(self, reason: str) -> None:
        self.learning_enabled = False
        self.learning_note = f"learning in operation switched off: {reason}"
        log.warning("learning in operation off", extra={"axis": self.config.name,
                                                        "reason": reason})
        self._events.changed()
