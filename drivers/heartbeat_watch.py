"""Waiting for a heartbeat that shows something: the confirmations of uploads and selections.

The host believes what the board's heartbeat reports, not what an acknowledgement says
(``drivers/protocol/PROTOCOL.md``, "Integrity"). A caller arms a *verdict* (a function of a
heartbeat) and awaits the future; every heartbeat is fed to the armed verdicts, on the
loop, in bus order. Arming is synchronous, so a verdict armed inside a frame callback also
sees the heartbeat that follows in the same batch of frames.
"""

from __future__ import annotations

import asyncio
from collections.abc import Callable

from piezo_ilc.drivers.board_status import BoardStatus
from piezo_ilc.drivers.errors import BoardError

# verdict(status, fresh_banks) -> True when the heartbeat shows what is awaited, False to
# keep waiting; raising a BoardError ends the wait with it. ``fresh_banks``: the banks whose
# BANK_STATUS frame arrived with this heartbeat (a lost frame leaves the older report).
Verdict = Callable[[BoardStatus, frozenset[int]], bool]


class HeartbeatWatch:
    """Armed verdicts and their futures (loop side only)."""

    def __init__(self) -> None:
        self._armed: list[tuple[Verdict, asyncio.Future[BoardStatus]]] = []

    def arm(self, verdict: Verdict) -> asyncio.Future[BoardStatus]:
        """A future resolved with the first heartbeat for which ``verdict`` is True."""
        future: asyncio.Future[BoardStatus] = asyncio.get_running_loop().create_future()
        self._armed.append((verdict, future))
        return future

    def disarm(self, future: asyncio.Future[BoardStatus]) -> None:
        self._armed = [(v, f) for v, f in self._armed if f is not future]

    def feed(self, status: BoardStatus, fresh_banks: frozenset[int]) -> None:
        """Offer one heartbeat to every armed verdict."""
        still: list[tuple[Verdict, asyncio.Future[BoardStatus]]] = []
        for verdict, future in self._armed:
            if future.done():
                continue
            try:
                shown = verdict(status, fresh_banks)
            except BoardError as error:
                future.set_exception(error)
                continue
            if shown:
                future.set_result(status)
            else:
                still.append((verdict, future))
        self._armed = still

    def fail(self, error: BoardError) -> None:
        """End every wait with ``error``."""
        armed, self._armed = self._armed, []
        for _, future in armed:
            if not future.done():
                future.set_exception(error)
                future.exception()  # retrieved here: an abandoned waiter is no warning
