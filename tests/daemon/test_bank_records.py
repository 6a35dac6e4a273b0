"""Bookkeeping that follows the board (issue 18): an upload cancelled after the board
accepted it leaves the driver's record of that bank behind the board (the board holds the
new table, the driver the one it last confirmed there). A selection of that bank is then
checked against a stale CRC: TableMismatch, about half the runs of the issue. The switcher
counts such a bank as holding nothing until this session uploads it again.

The session here models the driver's documented behaviour (``BoardClient._content``: a
bank's confirmed upload, else the heartbeat's report) so the cancellation can land exactly
between the board's acceptance and the confirming heartbeat; the ledger, the books and
the switcher are the daemon's own.
"""

from __future__ import annotations

import asyncio
from pathlib import Path

import numpy as np
import numpy.typing as npt
import pytest

from piezo_ilc.drivers.errors import TableMismatch
from piezo_ilc.drivers.protocol.selection import BankContent, selection_crc
from piezo_ilc.drivers.protocol.tables import knot_code, table_crc32
from piezo_ilc.service.axis.board import AxisBoard, BankSwitch, BoardSession
from piezo_ilc.service.axis.books import TrialBooks
from piezo_ilc.service.axis.learning import LearningLink
from piezo_ilc.service.axis.switching import TableSwitcher, session_banks
from piezo_ilc.service.config import ActuatorConfig
from piezo_ilc.service.learning_config import LearningSettings
from piezo_ilc.service.learning_worker import LearningWorker, WorkerKind
from piezo_ilc.service.ledger import Ledger
from tests.rig import Recorder

F_HZ = 10.0
# what this client confirmed in each bank earlier (tables of an older state)
EARLIER = [BankContent(0x1111, 0), BankContent(0x2222, 0), BankContent(0x3333, 0)]


class DriverLikeSession:
    """Board truth (the heartbeat) and the driver's confirmed records, kept apart."""

    telemetry_block_size = 1

    def __init__(self) -> None:
        self.board: list[BankContent | None] = list(EARLIER)
        self.records: list[BankContent | None] = list(EARLIER)
        self.selection: tuple[int, int] | None = (0, 0)
        self.crc: int | None = selection_crc(EARLIER[0], EARLIER[0])
        self.activated = self.crc  # the driver's: what this host's own SELECT made run
        self.selects = 0
        self.confirm = asyncio.Event()  # the heartbeat that confirms an upload
        self.confirm.set()
        self.accepted = asyncio.Event()
        self.uploads: list[int] = []

    def bank_contents(self) -> tuple[BankContent | None, ...]:
        return tuple(self.board)

    def running_selection(self) -> tuple[int, int] | None:
        return self.selection

    def reported_crc(self) -> int | None:
        return self.crc

    def activated_crc(self) -> int | None:
        return self.activated

    async def upload_table(self, codes: npt.NDArray[np.int16], bank: int,
                           knot_hz: float | None = None) -> int:
        assert self.selection is None or bank not in self.selection, "wrote a running bank"
        self.uploads.append(bank)
        content = BankContent(table_crc32(codes), knot_code(knot_hz))
        self.board[bank] = content  # the board accepted it ...
        self.accepted.set()
        await self.confirm.wait()  # ... the driver records it once a heartbeat shows it
        self.records[bank] = content
        return content.crc32

    def _content(self, bank: int) -> BankContent:
        record = self.records[bank]
        board = self.board[bank]
        return record if record is not None else (board or BankContent(0, 0))

    async def select_banks(self, low: int, high: int,
                           at_alpha_rad: float | None = None) -> BankSwitch:
        expected = selection_crc(self._content(low), self._content(high))
        low_c, high_c = self.board[low], self.board[high]
        assert low_c is not None and high_c is not None
        actual = selection_crc(low_c, high_c)
        if actual != expected:
            raise TableMismatch(expected, actual, (low, high))
        self.selection, self.crc, self.activated = (low, high), actual, actual
        self.selects += 1
        return BankSwitch((low, high), 0.0)


async def _switcher(tmp_path: Path, session: DriverLikeSession) -> tuple[TableSwitcher, Ledger]:
    config = ActuatorConfig(name="x", bus={"interface": "virtual", "channel": "unused"})
    ledger = Ledger(tmp_path / "ledger.sqlite3")
    learning = LearningLink(LearningSettings())
    learning.adopt_initial(await asyncio.to_thread(
        ledger.save_state, "x", None, learning.initial_new_state()))
    books = TrialBooks(config, ledger, Recorder(), learning, LearningWorker(WorkerKind.THREAD))

    async def opener() -> BoardSession:
        return session

    board = AxisBoard("x", opener)
    board.adopt(session)
    return TableSwitcher(board, books, learning), ledger


@pytest.mark.timeout(30)
async def test_an_upload_cancelled_after_the_board_accepted_it_is_uploaded_again(
    tmp_path: Path,
) -> None:
    session = DriverLikeSession()
    switcher, ledger = await _switcher(tmp_path, session)
    try:
        # the upload is cancelled (a halt, a stop) after the board accepted the table
        session.confirm.clear()
        cancelled = asyncio.create_task(switcher.install(session, F_HZ))
        await session.accepted.wait()
        cancelled.cancel()
        with pytest.raises(asyncio.CancelledError):
            await cancelled
        bank = session.uploads[-1]
        assert session.board[bank] != session.records[bank]  # the driver is behind the board
        assert session_banks(session).unsure == {bank}
        # the next switch to the same tables: uploaded again, no TableMismatch
        session.confirm.set()
        switch = await switcher.install(session, F_HZ)
        assert len(session.uploads) == 2  # uploaded again, not trusted from the heartbeat
        assert session.records[bank] == session.board[bank] or bank not in switch.selection
        assert session.crc == selection_crc(*(session.board[b] for b in switch.selection))
        assert session_banks(session).unsure == set()
        # the table that ran has its row
        crcs = {row.crc32 for row in ledger.table_sets("x")}
        ran = {session.board[b].crc32 for b in switch.selection}  # type: ignore[union-attr]
        assert ran <= crcs, (ran, crcs)
    finally:
        ledger.close()


@pytest.mark.timeout(30)
async def test_tables_running_by_another_nodes_select_are_selected_again(
    tmp_path: Path,
) -> None:
    # Issue 18, walk-through under attack: another node's SELECT makes the board run the
    # very tables the next trial wants, while this host last activated others. Taking
    # "the board runs them already" from the heartbeat left the driver checking against
    # the others: a later rogue SELECT of those went unnoticed, and the row named tables
    # that did not run in its window.
    session = DriverLikeSession()
    switcher, ledger = await _switcher(tmp_path, session)
    try:
        switch = await switcher.install(session, F_HZ)
        wanted = session.crc
        mine = session.selection
        await session.select_banks(0, 0)  # this host runs other tables since ...
        assert session.activated != wanted
        session.selection, session.crc = mine, wanted  # ... a rogue SELECT put them back
        switcher._board.running_crc = None  # the daemon forgot what runs (a mismatch)
        selects = session.selects
        switch = await switcher.install(session, F_HZ)
        assert session.selects == selects + 1  # selected by this host, not assumed
        assert switch.selection == mine and session.activated == wanted
        assert switcher._board.running_crc == wanted
    finally:
        ledger.close()
