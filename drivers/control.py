"""Control side of the client: the host -> board control messages of one board.

- :class:`CommandChannel`: COMMAND and SELECT round trips, each with a fresh token,
  answered by the COMMAND_ACK that echoes it (BoardTimeout after COMMAND_ACK_TIMEOUT_S,
  CommandNacked on a refusal); :meth:`CommandChannel.send_now` sends a command
  synchronously (the e-stop path) and hands back the acknowledgement as a future.
  (Motion is queued ahead on the board by :mod:`drivers.motion_feed`.)

Both send through the client (``send(base_id, payload)``); the client decides when a
request is allowed (connected, or an e-stop to a silent board).
"""

from __future__ import annotations

import asyncio
from collections.abc import Callable

from piezo_ilc.drivers.errors import BoardError, BoardTimeout, CommandNacked
from piezo_ilc.drivers.protocol import codec
from piezo_ilc.drivers.protocol.constants import (
    COMMAND_ID,
    SELECT_ID,
    Command,
    CommandResult,
)

# Commands that bring the board to rest (or clear its latch): a table mismatch or an e-stop
# seen in a heartbeat does not fail them, their acknowledgement still counts.
REST_COMMANDS = frozenset({Command.STOP, Command.DISABLE, Command.ESTOP, Command.CLEAR_FAULT})


class CommandChannel:
    """COMMAND (and SELECT) / COMMAND_ACK round trips of one board, matched by token."""

    def __init__(self, send: Callable[[int, bytes], None], *, ack_timeout_s: float) -> None:
        self._send = send
        self._ack_timeout_s = ack_timeout_s
        self._token = 0
        self._acks: dict[int, tuple[Command, asyncio.Future[codec.CommandAck]]] = {}

    def _open(self, command: Command) -> tuple[int, asyncio.Future[codec.CommandAck]]:
        self._token = (self._token + 1) & 0xFF
        future: asyncio.Future[codec.CommandAck] = asyncio.get_running_loop().create_future()
        self._acks[self._token] = (command, future)
        return self._token, future

    async def request(self, command: Command, argument: int = 0) -> codec.CommandAck:
        """Send ``command`` and return the board's OK (CommandNacked otherwise)."""
        token, future = self._open(command)
        try:
            self._send(COMMAND_ID, codec.encode_command(
                codec.make_command(command, token, argument)))
            return await self._acknowledged(command, future)
        finally:
            self._acks.pop(token, None)

    def open_select(self) -> tuple[int, asyncio.Future[codec.CommandAck]]:
        """A token for a SELECT frame and the future of its acknowledgement."""
        return self._open(Command.SELECT_BANKS)

    async def select(self, frame: codec.SelectFrame,
                     future: asyncio.Future[codec.CommandAck]) -> codec.CommandAck:
        """Send a SELECT frame (token from :meth:`open_select`) and await its OK."""
        try:
            self._send(SELECT_ID, codec.encode_select(frame))
            return await self._acknowledged(Command.SELECT_BANKS, future)
        finally:
            self._acks.pop(frame.token, None)

    def send_now(self, command: Command) -> asyncio.Future[codec.CommandAck]:
        """Send ``command`` at once (synchronously, before returning); the future resolves
        with the board's COMMAND_ACK (whatever its result) or fails with BoardTimeout after
        the acknowledgement timeout."""
        token, future = self._open(command)
        try:
            self._send(COMMAND_ID, codec.encode_command(codec.make_command(command, token)))
        except BaseException:
            self._acks.pop(token, None)
            raise
        loop = asyncio.get_running_loop()

        def expire() -> None:
            self._acks.pop(token, None)
            if not future.done():
                future.set_exception(BoardTimeout(
                    f"{command.name}: no acknowledgement within {self._ack_timeout_s} s"))

        timer = loop.call_later(self._ack_timeout_s, expire)

        def settled(done: asyncio.Future[codec.CommandAck]) -> None:
            timer.cancel()
            self._acks.pop(token, None)
            if not done.cancelled():
                done.exception()  # retrieved: a caller may never await the acknowledgement

        future.add_done_callback(settled)
        return future

    async def _acknowledged(self, command: Command,
                            future: asyncio.Future[codec.CommandAck]) -> codec.CommandAck:
        try:
            async with asyncio.timeout(self._ack_timeout_s):
                ack = await future
        except TimeoutError as exc:
            if future.done() and not future.cancelled() and future.exception() is not None:
                raise
            raise BoardTimeout(
                f"{command.name}: no acknowledgement within {self._ack_timeout_s} s"
            ) from exc
        if ack.result is not CommandResult.OK:
            raise CommandNacked(command.name, ack.result)
        return ack

    def on_ack(self, ack: codec.CommandAck) -> None:
        """A COMMAND_ACK from the board: the answer to the request with its token, if any."""
        entry = self._acks.get(ack.token)
        if entry is None or entry[1].done():
            return
        command, future = entry
        if ack.command is not command:
            return  # another request's token (a foreign host, a late answer)
        future.set_result(ack)

    def fail(self, error: BoardError, *, spare_rest_commands: bool = False) -> None:
        """End every request in flight with ``error`` (but those in REST_COMMANDS when
        ``spare_rest_commands``)."""
        for command, future in list(self._acks.values()):
            if spare_rest_commands and command in REST_COMMANDS:
                continue
            if not future.done():
                future.set_exception(error)
                future.exception()  # retrieved here: an abandoned waiter is no warning
