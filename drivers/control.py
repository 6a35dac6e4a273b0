"""Control side of the client: the host -> board control messages of one board.

- :class:`CommandChannel`: COMMAND round trips, each with a fresh token, answered by the
  COMMAND_ACK that echoes it (BoardTimeout after COMMAND_ACK_TIMEOUT_S, CommandNacked on
  a refusal).
- :class:`SetpointStream`: the f_alpha set-point stream that feeds the board's watchdog.
  A frame goes out at once on every change and then every period (SETPOINT_PERIOD_S: five
  per 100 ms watchdog window), each with the next sequence number (the board latches
  SETPOINT_SEQUENCE on a gap). :class:`drivers.client.BoardClient` runs
  :meth:`SetpointStream.run` as a task from ``connect()`` to ``close()``.

Both send through the client (``send(base_id, payload)``); the client decides when a
request is allowed (connected, or an e-stop to a silent board).
"""

from __future__ import annotations

import asyncio
from collections.abc import Callable

from piezo_ilc.drivers.board_status import Counters
from piezo_ilc.drivers.errors import BoardError, BoardTimeout, BusError, CommandNacked
from piezo_ilc.drivers.protocol import codec
from piezo_ilc.drivers.protocol.constants import COMMAND_ID, SETPOINT_ID, Command, CommandResult


class CommandChannel:
    """COMMAND / COMMAND_ACK round trips of one board, matched by token."""

    def __init__(self, send: Callable[[int, bytes], None], *, ack_timeout_s: float) -> None:
        self._send = send
        self._ack_timeout_s = ack_timeout_s
        self._token = 0
        self._acks: dict[int, asyncio.Future[codec.CommandAck]] = {}

    async def request(self, command: Command, argument: int = 0) -> codec.CommandAck:
        """Send ``command`` and return the board's OK (CommandNacked otherwise)."""
        loop = asyncio.get_running_loop()
        self._token = (self._token + 1) & 0xFF
        token = self._token
        future: asyncio.Future[codec.CommandAck] = loop.create_future()
        self._acks[token] = future
        try:
            self._send(COMMAND_ID, codec.encode_command(
                codec.make_command(command, token, argument)))
            try:
                async with asyncio.timeout(self._ack_timeout_s):
                    ack = await future
            except TimeoutError as exc:
                if future.done() and not future.cancelled() and future.exception() is not None:
                    raise
                raise BoardTimeout(
                    f"{command.name}: no acknowledgement within {self._ack_timeout_s} s"
                ) from exc
        finally:
            self._acks.pop(token, None)
        if ack.result is not CommandResult.OK:
            raise CommandNacked(command.name, ack.result)
        return ack

    def on_ack(self, ack: codec.CommandAck) -> None:
        """A COMMAND_ACK from the board: the answer to the request with its token, if any."""
        future = self._acks.get(ack.token)
        if future is not None and not future.done():
            future.set_result(ack)

    def fail(self, error: BoardError) -> None:
        """End every request in flight with ``error``."""
        for future in list(self._acks.values()):
            if not future.done():
                future.set_exception(error)
                future.exception()  # retrieved here: an abandoned waiter is no warning


class SetpointStream:
    """Sends the current f_alpha with ``send(base_id, payload)`` now and every period."""

    def __init__(self, send: Callable[[int, bytes], None], counters: Counters, *,
                 period_s: float, on_bus_error: Callable[[BusError], None]) -> None:
        self.frequency_hz = 0.0
        """f_alpha [Hz] of the next frame; assign to change it without waking the stream."""
        self._send = send
        self._counters = counters
        self._period_s = period_s
        self._on_bus_error = on_bus_error
        self._sequence = 0
        self._wake: asyncio.Event | None = None

    def start(self) -> None:
        """Called on the loop before :meth:`run` is scheduled."""
        self._wake = asyncio.Event()

    def set(self, hz: float) -> None:
        """Send ``hz`` now (validated by the caller) and from then on every period."""
        self.frequency_hz = float(hz)
        if self._wake is not None:
            self._wake.set()

    def send_now(self) -> None:
        """One frame with the current f_alpha (BusError if the bus refuses it)."""
        frame = codec.make_setpoint(self.frequency_hz, self._sequence)
        self._send(SETPOINT_ID, codec.encode_setpoint(frame))
        self._sequence = (self._sequence + 1) & 0xFF
        self._counters.add("setpoints_sent")

    async def run(self) -> None:
        wake = self._wake
        assert wake is not None, "start() first"
        while True:
            try:
                self.send_now()
            except BusError as exc:
                self._on_bus_error(exc)
            wake.clear()
            try:
                async with asyncio.timeout(self._period_s):
                    await wake.wait()
            except TimeoutError:
                pass
