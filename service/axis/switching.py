"""Putting the learned tables on the board, standing or walking, and the books of what
it ran.

At a step frequency f the model runs the blend of two knot tables (``LearningLink.
board_pair``); the switcher brings them into the board's banks (never writing a bank the
board runs, ``banks.plan_selection``) and selects them: at once when the board stands;
while it walks, at a commutation angle the caller names (``None``: the next cycle
boundary), so the motion never stops for new tables. Where the selection took over comes
back as a ``BankSwitch``: the first sample of the next window belongs to the new tables.
Used by the campaign (between trials and as f crosses a knot, ``TrialSwitching``) and by
the operation.

Bookkeeping that follows the board (issue 18):

- a table is recorded (``table_sets``) when a selection that holds it took over, unless
  it has its row already: whichever switch (or session, before a board fault) uploaded
  it, a table the board ran has its row;
- a bank whose upload did not complete (cancelled by a halt or a stop, failed) is one this
  host no longer knows: the driver keeps the content it last confirmed there while the
  board may hold the new one, so a selection of it would be checked against a stale CRC
  (TableMismatch). Until this session uploads it again, such a bank counts as holding
  nothing, and a table it may hold is uploaded again.
"""

from __future__ import annotations

import asyncio
import time
import weakref
from collections.abc import Awaitable, Callable
from dataclasses import dataclass, field
from typing import Protocol

from piezo_ilc.drivers.errors import UploadRejected
from piezo_ilc.drivers.protocol.selection import BankContent, selection_crc
from piezo_ilc.service.axis.banks import BoardTable, SelectionStep, plan_selection
from piezo_ilc.service.axis.board import (
    BOARD_FAULTS,
    AxisBoard,
    BankSwitch,
    BoardSession,
    bounded,
)
from piezo_ilc.service.axis.books import ClosedTrial, JudgedTrial, TrialBooks
from piezo_ilc.service.axis.learning import LearningLink
from piezo_ilc.service.axis.live import LiveValues
from piezo_ilc.service.axis.tasks import cancel_and_wait, failure_of, spawn
from piezo_ilc.service.axis.window import FIRST_SAMPLE
from piezo_ilc.service.learning import RateAwareState
from piezo_ilc.service.timeouts import SWITCH_SLACK_S, UPLOAD_TIMEOUT_S


@dataclass
class SessionBanks:
    """What this host knows of one session's banks beyond the board's heartbeat."""

    unsure: set[int] = field(default_factory=set)  # an upload there did not complete


# Per session (the runner's and the operation's switchers share an axis's session): a new
# session, with a new driver client that knows nothing of the banks, starts afresh.
_SESSION_BANKS: weakref.WeakKeyDictionary[BoardSession, SessionBanks] = (
    weakref.WeakKeyDictionary()
)


def session_banks(session: BoardSession) -> SessionBanks:
    banks = _SESSION_BANKS.get(session)
    if banks is None:
        banks = _SESSION_BANKS[session] = SessionBanks()
    return banks


def usable_contents(session: BoardSession) -> tuple[BankContent | None, ...]:
    """The heartbeat's bank contents, but nothing in a bank whose upload did not complete
    (unless the board runs it: a running bank is never written anyway)."""
    held = list(session.bank_contents())
    running = session.running_selection() or ()
    for bank in session_banks(session).unsure:
        if bank not in running:
            held[bank] = None
    return tuple(held)


@dataclass(frozen=True)
class Prepared:
    """Tables for a selection, uploaded as far as the board allows before switching."""

    step_frequency_hz: float
    low: BoardTable
    high: BoardTable
    steps: tuple[SelectionStep, ...]
    state_id: int | None = None  # the learned state they come from (None: not committed yet)

    @property
    def crc(self) -> int:
        """The selection CRC the board will report once it runs them."""
        return selection_crc(self.low.content, self.high.content)


class TableSwitcher:
    """Uploads the tables the model wants at a step frequency and selects them."""

    def __init__(self, board: AxisBoard, books: TrialBooks, learning: LearningLink) -> None:
        self._board = board
        self._books = books
        self._learning = learning

    def wanted_crc(self, step_frequency_hz: float, state: RateAwareState | None = None) -> int:
        low, high = self._learning.board_pair(step_frequency_hz, state)
        return selection_crc(low.content, high.content)

    def needed(self, step_frequency_hz: float) -> bool:
        """The board does not run (as last confirmed) what the model wants at this f."""
        return self.wanted_crc(step_frequency_hz) != self._board.running_crc

    async def upload(
        self,
        session: BoardSession,
        step_frequency_hz: float,
        state: RateAwareState | None = None,
    ) -> Prepared:
        """Write what the first step needs into banks the board does not run (``state``:
        a state about to be committed; UploadRejected: the board said no, its tables
        stay)."""
        low, high = self._learning.board_pair(step_frequency_hz, state)
        steps = plan_selection(usable_contents(session), session.running_selection(), low, high)
        prepared = Prepared(step_frequency_hz, low, high, steps,
                            self._learning.state_id if state is None else None)
        if steps:
            await self._write(session, prepared, steps[0])
        return prepared

    async def _write(self, session: BoardSession, prepared: Prepared,
                     step: SelectionStep) -> None:
        banks = session_banks(session)
        for bank, table in step.uploads:
            banks.unsure.add(bank)  # until the board confirmed it: cancelled, it stays
            await bounded(
                session.upload_table(table.tables.to_dac_codes(), bank, table.knot_hz),
                UPLOAD_TIMEOUT_S,
                f"table upload to bank {bank}",
            )
            banks.unsure.discard(bank)

    async def switch(
        self,
        session: BoardSession,
        prepared: Prepared,
        at_alpha_rad: float | None = None,
        record: bool = True,
    ) -> BankSwitch:
        """Select the prepared tables (the last step at ``at_alpha_rad``; an earlier,
        bridging step at once) and record them (``record=False``: the caller does, once
        the state behind them is committed)."""
        switch: BankSwitch | None = None
        for number, step in enumerate(prepared.steps):
            if number > 0:
                await self._write(session, prepared, step)
            last = number == len(prepared.steps) - 1
            switch = await session.select_banks(*step.select, at_alpha_rad if last else None)
        if switch is None:  # the board runs them already
            running = session.running_selection()
            assert running is not None
            if session.activated_crc() == prepared.crc:
                switch = BankSwitch(running, float("nan"))
            else:
                # it runs them, but not by this host's SELECT (another node's, a selection
                # the driver never confirmed): selected again, so the driver judges every
                # heartbeat against them (issue 18: a row named tables that then ran only
                # because a rogue SELECT had put them back)
                switch = await session.select_banks(*running, at_alpha_rad)
        self._board.running_crc = prepared.crc
        self._books.table_crc = prepared.crc  # what the next window runs, as confirmed
        if record:
            await self.record(session, prepared, switch, prepared.state_id)
        return switch

    async def record(
        self, session: BoardSession, prepared: Prepared, switch: BankSwitch,
        state_id: int | None,
    ) -> None:
        """The tables took over: every table of the selections that ran goes into the
        ledger unless it has its row already (whichever switch, or session, uploaded it),
        with ``state_id`` (the state the tables come from), the waveform to the
        observers."""
        ran: dict[int, BoardTable] = {}
        for step in prepared.steps[:-1]:  # bridging steps: what they uploaded ran alone
            ran.update((bank, table) for bank, table in step.uploads if bank in step.select)
        low_bank, high_bank = switch.selection
        ran[low_bank], ran[high_bank] = prepared.low, prepared.high
        await self._books.record_tables(
            prepared.crc, switch.selection,
            [(bank, table, state_id) for bank, table in sorted(ran.items(), key=lambda e: e[0])],
            prepared.step_frequency_hz,
        )

    async def install(
        self, session: BoardSession, step_frequency_hz: float, at_alpha_rad: float | None = None
    ) -> BankSwitch:
        """Upload and switch in one go."""
        prepared = await self.upload(session, step_frequency_hz)
        return await self.switch(session, prepared, at_alpha_rad)


@dataclass
class SwitchAhead:
    """The early switch of a steady trial, made during it (``TrialSwitching.switch_ahead``):
    its tables go in at once, the selection waits for ``release`` (the α where the window
    ends, and the board time to reach it); ``crc`` is the selection the board may run from
    that α on, once it was sent."""

    released: asyncio.Future[float]
    ended: asyncio.Future[None]  # the window is complete
    task: asyncio.Task[tuple[Prepared, BankSwitch] | None] | None = None
    crc: int | None = None
    reach_s: float = 0.0

    def release(self, at_alpha_rad: float, reach_s: float) -> None:
        """Select at ``at_alpha_rad``, which the board reaches in about ``reach_s``."""
        if not self.released.done():
            self.reach_s = max(0.0, reach_s)
            self.released.set_result(at_alpha_rad)

    def finish(self) -> None:
        """The window is complete (a selection that needs a bridge may go in now)."""
        if not self.ended.done():
            self.ended.set_result(None)


class SwitchTiming(Protocol):
    """Where a campaign's switching time goes (``runner.CampaignTiming``)."""

    uploads_s: list[float]
    uploads_ahead_s: list[float]
    boundary_waits_s: list[float]
    updated_switches_s: list[float]


@dataclass(frozen=True)
class BetweenTrials:
    """What ``TrialSwitching.learn_and_switch`` leaves behind.

    ``closed`` is committed whatever else happened; ``start_alpha`` is where the next
    trial may start (``FIRST_SAMPLE``: at once; None: its tables still have to be made
    sure of); ``board_error`` is a board fault raised while switching after the trial was
    judged: the caller counts the committed trial first, then raises it (a committed
    trial is never run, or numbered, again).
    """

    closed: ClosedTrial
    start_alpha: float | None
    board_error: BaseException | None = None


class TrialSwitching:
    """A campaign's table switches while it walks: between trials (the next trial's
    tables of the model before the update while the trial is learned; again after it
    when the update changed them, while the ledger commits) and as f crosses a knot."""

    def __init__(
        self,
        name: str,
        board: AxisBoard,
        books: TrialBooks,
        switcher: TableSwitcher,
        live: LiveValues,
        timing: Callable[[], SwitchTiming],
        switch_alpha: Callable[[], float | None],
        on_uploading: Callable[[], None],
    ) -> None:
        self.name = name
        self._board = board
        self._books = books
        self._switcher = switcher
        self._live = live
        self._timing = timing
        self._switch_alpha = switch_alpha
        self._on_uploading = on_uploading

    def switch_ahead(self, session: BoardSession, next_hz: float,
                     trial_index: int) -> SwitchAhead | None:
        """While a steady trial runs, write the next trial's tables (the model's before the
        update) into banks the board does not run, and select them for the α where the
        window ends (``SwitchAhead.release``): the switch after the window is the board's,
        on its own clock, with nothing lost to the upload or to the host's reaction. None
        when the board runs them already. The holder passes ``SwitchAhead.task`` to
        ``learn_and_switch`` as the early switch, or cancels it when the trial fails."""
        if not self._switcher.needed(next_hz):
            return None
        loop = asyncio.get_running_loop()
        ahead = SwitchAhead(loop.create_future(), loop.create_future())

        async def upload_then_select() -> tuple[Prepared, BankSwitch] | None:
            began = time.monotonic()
            try:
                prepared = await self._switcher.upload(session, next_hz)
            except UploadRejected:
                return None  # retried, and paused on, before the next trial
            self._timing().uploads_ahead_s.append(time.monotonic() - began)
            if len(prepared.steps) > 1:
                # a bridging selection (a bank of the running selection must be written)
                # is made at once: never inside the window, so after it, walking
                await ahead.ended
                return await self.switch_walking(session, next_hz)
            at_alpha = await ahead.released
            ahead.crc = prepared.crc  # from here on the board may run them
            switching = time.monotonic()
            switch = await bounded(
                self._switcher.switch(session, prepared, at_alpha),
                ahead.reach_s + 1.0 / abs(self._board.commanded_hz) + SWITCH_SLACK_S,
                "table switch at the end of a window",
            )
            self._timing().boundary_waits_s.append(time.monotonic() - switching)
            return prepared, switch

        ahead.task = spawn(upload_then_select(), f"axis-{self.name}-switch-ahead",
                           f"{self.name}: tables of {next_hz:g} Hz after trial {trial_index}")
        return ahead

    async def learn_and_switch(
        self,
        session: BoardSession,
        judge: Callable[[], Awaitable[JudgedTrial]],
        walking: bool,
        next_hz: float | None,
        trial_index: int,
        switched_ahead: asyncio.Task[tuple[Prepared, BankSwitch] | None] | None = None,
    ) -> BetweenTrials:
        """Judge the trial (``judge``) and commit it; walking on (``next_hz``: the next
        trial's first f, None when none follows), switch the next trial's tables in
        (``switched_ahead``: the early switch made during the trial, ``switch_ahead``)."""
        switcher = self._switcher
        following = next_hz is not None
        early = switched_ahead
        # The next trial's tables as the model holds them now go in while this trial is
        # learned from: a trial updates the knots it walked at, so they are usually the
        # new model's too, and the next window's lead-in then runs meanwhile.
        if early is None and walking and next_hz is not None and switcher.needed(next_hz):
            early = spawn(self.switch_walking(session, next_hz),
                          f"axis-{self.name}-early-switch",
                          f"{self.name}: early switch to the tables of {next_hz:g} Hz")
        try:
            judged = await judge()
        except BaseException:
            await cancel_and_wait(early, f"{self.name}: early switch (trial not judged)")
            raise
        commit = spawn(self._books.commit(judged), f"axis-{self.name}-commit",
                       f"{self.name}: commit of trial {trial_index}")
        early_switch: tuple[Prepared, BankSwitch] | None = None
        updated_switch: tuple[Prepared, BankSwitch] | None = None
        changed = False  # the update changed the next trial's tables
        board_error: BaseException | None = None
        try:
            try:
                if early is not None:
                    early_switch = await early
                state = self._books.state_of(judged) if walking else None
                if state is not None and next_hz is not None and (
                    switcher.wanted_crc(next_hz, state) != self._board.running_crc
                ):
                    changed = True
                    self._on_uploading()
                    began = time.monotonic()
                    updated_switch = await self.switch_walking(session, next_hz, state)
                    self._timing().updated_switches_s.append(time.monotonic() - began)
            except BOARD_FAULTS as exc:
                board_error = exc  # the commit completes all the same (below)
            closed = await commit
        except BaseException:
            # cancelled (stop, e-stop) or the ledger failed: a commit under way finishes
            # in its thread; the next start re-reads the ledger (prepare_campaign)
            await cancel_and_wait(early, f"{self.name}: early switch")
            await cancel_and_wait(commit, f"{self.name}: commit of trial {trial_index}")
            raise
        if updated_switch is not None:  # its state is committed now: its id is known
            prepared, switch = updated_switch
            await switcher.record(session, prepared, switch, closed.committed.state_id)
        if board_error is not None:
            return BetweenTrials(closed, None, board_error)
        if updated_switch is not None:
            return BetweenTrials(closed, updated_switch[1].alpha_rad)
        if early_switch is not None and not changed:
            return BetweenTrials(closed, early_switch[1].alpha_rad)
        if walking and following and next_hz is not None and not switcher.needed(next_hz):
            return BetweenTrials(closed, FIRST_SAMPLE)  # the same tables: start at once
        return BetweenTrials(closed, None)

    async def switch_walking(
        self, session: BoardSession, step_frequency_hz: float,
        state: RateAwareState | None = None,
    ) -> tuple[Prepared, BankSwitch] | None:
        """Upload and select the model's tables for ``step_frequency_hz`` (``state``: one
        about to be committed; default the current one) at once, walking; None when the
        board refused the upload (retried, and paused on, before the next trial). Tables
        of the current state are recorded as they take over; those of ``state`` by the
        caller, once it is committed."""
        began = time.monotonic()
        try:
            prepared = await self._switcher.upload(session, step_frequency_hz, state)
        except UploadRejected:
            return None
        switching = time.monotonic()
        self._timing().uploads_s.append(switching - began)
        switch = await bounded(
            self._switcher.switch(session, prepared, self._switch_alpha(),
                                  record=prepared.state_id is not None),
            1.0 / abs(self._board.commanded_hz) + SWITCH_SLACK_S,
            "table switch while walking",
        )
        self._timing().boundary_waits_s.append(time.monotonic() - switching)
        return prepared, switch

    def follow(
        self, session: BoardSession, frequency_hz: float, pending: asyncio.Task[None] | None
    ) -> asyncio.Task[None] | None:
        """A trial whose f_α crosses a knot (a ramp, a stepped profile) needs the next pair
        of knot tables: selected at once, in a held task (one at a time); its failure
        ends the trial as a board fault."""
        if pending is not None:
            if not pending.done():
                return pending
            error = failure_of(pending)
            if error is not None:
                raise error
        if not self._switcher.needed(frequency_hz):
            return None

        async def switch() -> None:
            prepared = await self._switcher.upload(session, frequency_hz)
            await self._switcher.switch(session, prepared, self._live.alpha_rad)

        return spawn(switch(), f"axis-{self.name}-follow",
                     f"{self.name}: knot switch to {frequency_hz:g} Hz")
