"""Putting the learned tables on the board, standing or walking.

The tables go to the inactive bank (verified by CRC on the board) and the board switches
to it: at once when it stands, at the next cycle boundary while it walks, so the motion
never stops for new tables. Where the switch took effect comes back as a ``BankSwitch``:
the first sample of the next window belongs to the new tables. Used by the campaign
(between trials) and by the operation (while moving).
"""

from __future__ import annotations

from dataclasses import dataclass

from piezo_ilc.service.axis.board import AxisBoard, BankSwitch, BoardSession, bounded
from piezo_ilc.service.axis.books import TrialBooks
from piezo_ilc.service.axis.learning import LearningLink
from piezo_ilc.service.learning import WaveformTables
from piezo_ilc.service.timeouts import UPLOAD_TIMEOUT_S


@dataclass(frozen=True)
class Uploaded:
    """Tables written to a bank, not yet switched to."""

    bank: int
    crc: int


class TableSwitcher:
    """Uploads the axis's current tables and switches the board to them."""

    def __init__(self, board: AxisBoard, books: TrialBooks, learning: LearningLink) -> None:
        self._board = board
        self._books = books
        self._learning = learning

    @property
    def needed(self) -> bool:
        """The board does not run the current tables (as last confirmed)."""
        return self._learning.tables.crc32() != self._board.running_crc

    async def upload(
        self, session: BoardSession, tables: WaveformTables | None = None
    ) -> Uploaded:
        """Write the current tables (or ``tables``, those of a state about to be
        committed) to the inactive bank (UploadRejected: the board said no, the active
        tables stay)."""
        tables = self._learning.tables if tables is None else tables
        bank = await bounded(
            session.upload_tables(tables.to_dac_codes()), UPLOAD_TIMEOUT_S, "table upload"
        )
        return Uploaded(bank, tables.crc32())

    async def switch(
        self, session: BoardSession, uploaded: Uploaded, record: bool = True
    ) -> BankSwitch:
        """Switch to an uploaded bank (walking: at the next boundary), record the table set
        (``record=False``: the caller does, once the state behind it is committed)."""
        switch = await session.switch_bank(uploaded.bank)
        self._board.running_crc = uploaded.crc
        if record:
            await self.record(uploaded)
        return switch

    async def record(self, uploaded: Uploaded) -> None:
        """The table set is on the board and runs: into the ledger, to the observers."""
        await self._books.record_tables(uploaded.crc, uploaded.bank)

    async def install(self, session: BoardSession) -> BankSwitch:
        """Upload and switch in one go."""
        return await self.switch(session, await self.upload(session))
