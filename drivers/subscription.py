"""Async iterator over one stream of a client (telemetry batches or statuses)."""

from __future__ import annotations

import asyncio
from typing import Any, Generic, Self, TypeVar

from piezo_ilc.drivers.board_status import Counters

# Items kept for a slow consumer before the oldest are dropped (and counted).
SUBSCRIPTION_QUEUE_LENGTH = 1000
END = object()  # put by the client when it closes: the iteration ends


_T = TypeVar("_T")
END = object()


class Subscription(Generic[_T]):
    """Async iterator over one stream (telemetry batches or statuses) of a client.

    Ends when the client closes; raises the client's error (BoardLost, BusError) when the
    board is lost or the bus fails.
    """

    def __init__(self, owner: set[Subscription[_T]], counters: Counters) -> None:
        self._queue: asyncio.Queue[Any] = asyncio.Queue()
        self._owner = owner
        self._counters = counters
        owner.add(self)

    def put(self, item: Any) -> None:
        if self._queue.qsize() >= SUBSCRIPTION_QUEUE_LENGTH:
            self._queue.get_nowait()
            self._counters.add("batches_dropped")
        self._queue.put_nowait(item)

    def close(self) -> None:
        """Stop receiving (idempotent)."""
        self._owner.discard(self)

    def __aiter__(self) -> Self:
        return self

    async def __anext__(self) -> _T:
        item = await self._queue.get()
        if item is END:
            self.close()
            raise StopAsyncIteration
        if isinstance(item, BaseException):
            self.close()
            raise item
        result: _T = item
        return result
