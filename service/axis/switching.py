"""Putting the learned tables on the board, standing or walking.

At a step frequency f the model runs the blend of two knot tables (``LearningLink.
board_pair``); the switcher brings them into the board's banks (never writing a bank the
board runs, ``banks.plan_selection``) and selects them: at once when the board stands;
while it walks, at a commutation angle the caller names (``None``: the next cycle
boundary), so the motion never stops for new tables. Where the selection took over comes
back as a ``BankSwitch``: the first sample of the next window belongs to the new tables.
Used by the campaign (between trials and as f crosses a knot) and by the operation.
"""

from __future__ import annotations

from dataclasses import dataclass

from piezo_ilc.drivers.protocol.selection import selection_crc
from piezo_ilc.service.axis.banks import BoardTable, SelectionStep, plan_selection
from piezo_ilc.service.axis.board import AxisBoard, BankSwitch, BoardSession, bounded
from piezo_ilc.service.axis.books import TrialBooks
from piezo_ilc.service.axis.learning import LearningLink
from piezo_ilc.service.learning import RateAwareState
from piezo_ilc.service.timeouts import UPLOAD_TIMEOUT_S


@dataclass(frozen=True)
class Prepared:
    """Tables for a selection, uploaded as far as the board allows before switching."""

    step_frequency_hz: float
    low: BoardTable
    high: BoardTable
    steps: tuple[SelectionStep, ...]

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
        steps = plan_selection(session.bank_contents(), session.running_selection(), low, high)
        if steps:
            await self._write(session, steps[0])
        return Prepared(step_frequency_hz, low, high, steps)

    async def _write(self, session: BoardSession, step: SelectionStep) -> None:
        for bank, table in step.uploads:
            await bounded(
                session.upload_table(table.tables.to_dac_codes(), bank, table.knot_hz),
                UPLOAD_TIMEOUT_S,
                f"table upload to bank {bank}",
            )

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
                await self._write(session, step)
            last = number == len(prepared.steps) - 1
            switch = await session.select_banks(*step.select, at_alpha_rad if last else None)
        if switch is None:  # the board runs them already
            running = session.running_selection()
            assert running is not None
            switch = BankSwitch(running, float("nan"))
        self._board.running_crc = prepared.crc
        if record:
            await self.record(prepared, switch)
        return switch

    async def record(self, prepared: Prepared, switch: BankSwitch) -> None:
        """The tables are on the board and run: into the ledger, to the observers."""
        uploads = [pair for step in prepared.steps for pair in step.uploads]
        await self._books.record_tables(
            prepared.crc, switch.selection, uploads, prepared.step_frequency_hz
        )

    async def install(
        self, session: BoardSession, step_frequency_hz: float, at_alpha_rad: float | None = None
    ) -> BankSwitch:
        """Upload and switch in one go."""
        prepared = await self.upload(session, step_frequency_hz)
        return await self.switch(session, prepared, at_alpha_rad)
