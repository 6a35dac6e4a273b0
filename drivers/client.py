"""Asyncio client of one board: connect, upload and activate tables, commands, the f_alpha
set-point stream, status updates and telemetry batches.

The client owns the lifecycle, the public API and the reactions to heartbeats (connected,
lost, restarted); its parts: :mod:`drivers.receiver` decodes what the board sends (frames
handed over by python-can's notifier thread, decoded on the loop), :mod:`drivers.control`
sends commands and the set-point stream, :mod:`drivers.upload` transfers tables over
ISO-TP, :mod:`drivers.timeouts` names every timeout. All state changes happen on the loop.
Tasks owned by the client: the set-point stream and the silence supervisor, both cancelled
and awaited by :meth:`BoardClient.close`.
"""

from __future__ import annotations

import asyncio
import contextlib
import enum
from typing import Any, Self

import can
import numpy as np
import numpy.typing as npt

from piezo_ilc.drivers.board_status import BoardStatus, ClientStats, Counters, UploadResult
from piezo_ilc.drivers.bus import CanTransport
from piezo_ilc.drivers.control import CommandChannel, SetpointStream
from piezo_ilc.drivers.errors import (
    BoardError,
    BoardLost,
    BoardReset,
    BoardTimeout,
    BusError,
    NotConnected,
    ProtocolError,
)
from piezo_ilc.drivers.protocol import codec
from piezo_ilc.drivers.protocol.constants import TABLE_BANKS, Command, frame_id
from piezo_ilc.drivers.protocol.tables import encode_transfer, table_crc32, validate_codes
from piezo_ilc.drivers.receiver import FrameReceiver, call_in_loop
from piezo_ilc.drivers.stream import TelemetryBatch
from piezo_ilc.drivers.subscription import END, Subscription
from piezo_ilc.drivers.timeouts import (
    ACTIVATION_TIMEOUT_S,
    BOARD_SILENT_TIMEOUT_S,
    COMMAND_ACK_TIMEOUT_S,
    CONNECT_TIMEOUT_S,
    ISOTP_IDLE_TIMEOUT_S,
    RESET_DETECTION_S,
    SETPOINT_PERIOD_S,
    SUPERVISOR_PERIOD_S,
    UPLOAD_BASE_TIMEOUT_S,
    UPLOAD_PER_FRAME_TIMEOUT_S,
    ClientTimeouts,
)
from piezo_ilc.drivers.upload import TableUploader

__all__ = [  # the named timeouts (drivers.timeouts) are re-exported, as before the split
    "ACTIVATION_TIMEOUT_S", "BOARD_SILENT_TIMEOUT_S", "COMMAND_ACK_TIMEOUT_S",
    "CONNECT_TIMEOUT_S", "ISOTP_IDLE_TIMEOUT_S", "RESET_DETECTION_S", "SETPOINT_PERIOD_S",
    "SUPERVISOR_PERIOD_S", "UPLOAD_BASE_TIMEOUT_S", "UPLOAD_PER_FRAME_TIMEOUT_S",
    "BoardClient", "BoardStatus", "ClientState", "ClientStats", "ClientTimeouts",
    "Subscription", "UploadResult",
]


class ClientState(enum.Enum):
    CREATED = "created"
    CONNECTING = "connecting"
    CONNECTED = "connected"
    LOST = "lost"  # heartbeat silent; back to CONNECTED when it resumes
    CLOSED = "closed"


class BoardClient:
    """Host side of one board on a :class:`~drivers.bus.CanTransport`."""

    def __init__(self, transport: CanTransport, node_id: int, *, fd: bool = False,
                 setpoint_period_s: float = SETPOINT_PERIOD_S,
                 timeouts: ClientTimeouts | None = None) -> None:
        frame_id(0, node_id)
        if not setpoint_period_s > 0:
            raise ProtocolError("setpoint_period_s must be positive")
        self.transport = transport
        self.node_id = node_id
        self.fd = fd
        self.setpoint_period_s = setpoint_period_s
        self.timeouts = timeouts or ClientTimeouts()
        self.state = ClientState.CREATED
        self._loop: asyncio.AbstractEventLoop | None = None
        self._counters = Counters()
        self._uploader: TableUploader | None = None  # created by connect()
        self._telemetry_subs: set[Subscription[TelemetryBatch]] = set()
        self._status_subs: set[Subscription[BoardStatus]] = set()
        self._activation_waiters: list[tuple[int, asyncio.Future[None]]] = []
        self._connected: asyncio.Future[None] | None = None
        self._commands = CommandChannel(self._send, ack_timeout_s=self.timeouts.command_ack_s)
        self._receiver = FrameReceiver(
            self._counters, fd=fd, on_status=self._on_status, on_telemetry=self._on_telemetry,
            on_ack=self._commands.on_ack, on_upload_result=self._on_upload_result,
        )
        self._setpoints = SetpointStream(self._send, self._counters, period_s=setpoint_period_s,
                                         on_bus_error=self._handle_bus_error)
        self._tasks: list[asyncio.Task[None]] = []
        self._last_heartbeat = 0.0
        self._bus_fault: BusError | None = None

    # ---------------------------------------------------------------- lifecycle
    async def __aenter__(self) -> Self:
        await self.connect()
        return self

    async def __aexit__(self, *exc_info: object) -> None:
        await self.close()

    async def connect(self) -> None:
        """Attach to the bus and wait for the first heartbeat (BoardTimeout if none)."""
        if self.state is not ClientState.CREATED:
            raise NotConnected(f"connect() in state {self.state.value}")
        self.state = ClientState.CONNECTING
        loop = asyncio.get_running_loop()
        self._loop = loop
        self._setpoints.start()
        self._connected = loop.create_future()
        self._receiver.start(loop)
        self.transport.attach(self.node_id, self._receiver.on_frame,
                              self._on_bus_error_threadside)
        link = self.transport.isotp_link(
            self.node_id, fd=self.fd, error_handler=self._on_isotp_error_threadside,
            timeout_s=self.timeouts.isotp_s,
        )
        self._uploader = TableUploader(
            link, fd=self.fd, base_timeout_s=self.timeouts.upload_base_s,
            per_frame_timeout_s=self.timeouts.upload_per_frame_s,
            isotp_timeout_s=self.timeouts.isotp_s, require_connected=self._require_connected,
        )
        self._tasks = [
            asyncio.create_task(self._setpoints.run(), name=f"board{self.node_id}-setpoint"),
            asyncio.create_task(self._supervise(), name=f"board{self.node_id}-supervisor"),
        ]
        try:
            async with asyncio.timeout(self.timeouts.connect_s):
                await self._connected
        except TimeoutError as exc:
            await self.close()
            raise BoardTimeout(
                f"no heartbeat from board {self.node_id} within {self.timeouts.connect_s} s"
            ) from exc
        except BaseException:
            await self.close()
            raise

    async def close(self) -> None:
        """Stop the stream and tasks, detach from the bus (idempotent).

        The set-point stream stops with the client: the board's watchdog then halts it.
        """
        if self.state is ClientState.CLOSED:
            return
        was_attached = self.state is not ClientState.CREATED
        self.state = ClientState.CLOSED
        self._receiver.close()
        if was_attached:
            self._setpoints.frequency_hz = 0.0
            with contextlib.suppress(BusError):
                self._setpoints.send_now()  # leave the board commanded to stand still
        for task in self._tasks:
            task.cancel()
        for task in self._tasks:
            try:
                await task
            except asyncio.CancelledError:
                current = asyncio.current_task()
                if current is not None and current.cancelling():
                    raise
        self._tasks = []
        if was_attached:
            self.transport.detach(self.node_id)
            if self._uploader is not None:
                self.transport.release_link(self._uploader.link)
        self._fail_pending(NotConnected("client closed"))
        for sub in list(self._telemetry_subs) + list(self._status_subs):
            sub.put(END)
            sub.close()

    # ---------------------------------------------------------------- public API
    @property
    def status(self) -> BoardStatus | None:
        """Latest heartbeat, None before the first one."""
        return self._receiver.status

    @property
    def stats(self) -> ClientStats:
        """Snapshot of the counters."""
        return ClientStats(**self._counters.values)

    @property
    def isotp_frames_sent(self) -> int:
        """Frames the table-transfer channel has sent since connect()."""
        return 0 if self._uploader is None else self._uploader.frames_sent

    @property
    def step_frequency_hz(self) -> float:
        return self._setpoints.frequency_hz

    def status_updates(self) -> Subscription[BoardStatus]:
        """Async iterator of every heartbeat from now on."""
        self._require_open()
        return Subscription(self._status_subs, self._counters)

    def telemetry(self) -> Subscription[TelemetryBatch]:
        """Async iterator of telemetry batches from now on."""
        self._require_open()
        return Subscription(self._telemetry_subs, self._counters)

    def set_step_frequency(self, hz: float) -> None:
        """Set f_alpha [Hz]; the client's stream sends it now and every period."""
        codec.make_setpoint(hz, 0)  # validation: finite, within range (ProtocolError)
        self._require_open()
        self._setpoints.set(hz)

    async def enable(self) -> None:
        await self._command(Command.ENABLE)

    async def disable(self) -> None:
        self.set_step_frequency(0.0)
        await self._command(Command.DISABLE)

    async def stop(self) -> None:
        """f_alpha -> 0 now (stream and board), clamps held."""
        self.set_step_frequency(0.0)
        await self._command(Command.STOP)

    async def estop(self) -> None:
        """Emergency stop: the board goes to FAULT with outputs at 0 V."""
        self._setpoints.frequency_hz = 0.0
        await self._command(Command.ESTOP, allow_lost=True)

    async def zero_position(self) -> None:
        await self._command(Command.ZERO_POSITION)

    async def clear_fault(self) -> None:
        await self._command(Command.CLEAR_FAULT)

    async def activate_bank(self, bank: int) -> None:
        """Switch the board to ``bank``; returns once the board reports it active.

        A walking board switches at the next cycle boundary (alpha crossing a multiple of
        2π), so this waits up to a cycle; a board standing still switches at once.
        """
        if bank not in range(TABLE_BANKS):
            raise ProtocolError(f"bank {bank} outside 0..{TABLE_BANKS - 1}")
        loop = self._running_loop()
        waiter: asyncio.Future[None] = loop.create_future()
        entry = (bank, waiter)
        self._activation_waiters.append(entry)
        try:
            await self._command(Command.ACTIVATE_BANK, bank)
            status = self._receiver.status
            if status is not None and status.active_bank == bank and not (
                status.activation_pending
            ):
                return
            try:
                async with asyncio.timeout(self.timeouts.activation_s):
                    await waiter
            except TimeoutError as exc:
                if waiter.done() and waiter.exception() is not None:
                    raise
                raise BoardTimeout(f"bank {bank} not active after {self.timeouts.activation_s} s") \
                    from exc
        finally:
            if entry in self._activation_waiters:
                self._activation_waiters.remove(entry)

    async def upload_tables(self, codes: npt.NDArray[np.int16],
                            bank: int | None = None) -> UploadResult:
        """Upload (4, L) int16 DAC codes to ``bank`` (default: the inactive bank).

        Raises UploadRejected with the board's status; BoardTimeout, BoardReset, BoardLost.
        """
        checked = validate_codes(codes)
        self._require_connected()
        if bank is None:
            status = self._receiver.status
            assert status is not None  # connected implies a heartbeat
            bank = 1 - status.active_bank
        return await self.upload_transfer(encode_transfer(checked, bank),
                                          expected_crc=table_crc32(checked))

    async def upload_transfer(self, payload: bytes, *,
                              expected_crc: int | None = None) -> UploadResult:
        """Send one raw transfer payload (``drivers.protocol.tables``) and await the verdict."""
        if self._uploader is None:
            raise NotConnected("upload before connect()")
        return await self._uploader.transfer(payload, expected_crc=expected_crc)

    # ---------------------------------------------------------------- internals
    def _running_loop(self) -> asyncio.AbstractEventLoop:
        if self._loop is None:
            raise NotConnected("client not connected")
        return self._loop

    def _require_open(self) -> None:
        if self.state is ClientState.CLOSED:
            raise NotConnected("client closed")

    def _require_connected(self) -> None:
        if self.state is ClientState.LOST:
            raise BoardLost(f"board {self.node_id} is silent")
        if self.state is not ClientState.CONNECTED:
            raise NotConnected(f"client {self.state.value}")
        if self._bus_fault is not None:
            raise self._bus_fault

    def _send(self, base: int, data: bytes) -> None:
        self.transport.send(can.Message(arbitration_id=frame_id(base, self.node_id),
                                        data=data, is_extended_id=False))

    async def _command(self, command: Command, argument: int = 0, *,
                       allow_lost: bool = False) -> codec.CommandAck:
        if not (allow_lost and self.state is ClientState.LOST):
            self._require_connected()
        return await self._commands.request(command, argument)

    async def _supervise(self) -> None:
        loop = self._running_loop()
        while True:
            await asyncio.sleep(SUPERVISOR_PERIOD_S)
            silent_s = loop.time() - self._last_heartbeat
            if self.state is ClientState.CONNECTED and silent_s > self.timeouts.board_silent_s:
                self.state = ClientState.LOST
                lost = BoardLost(
                    f"board {self.node_id}: no heartbeat for {self.timeouts.board_silent_s} s"
                )
                self._fail_pending(lost)
                self._terminate_subscriptions(lost)

    def _fail_pending(self, error: BoardError) -> None:
        self._commands.fail(error)
        futures: list[asyncio.Future[Any]] = [w for _, w in self._activation_waiters]
        if self._connected is not None:
            futures.append(self._connected)
        for future in futures:
            if not future.done():
                future.set_exception(error)
                future.exception()  # retrieved here: an abandoned waiter is no warning
        if self._uploader is not None:
            self._uploader.fail(error)

    def _terminate_subscriptions(self, error: BoardError) -> None:
        for sub in list(self._telemetry_subs) + list(self._status_subs):
            sub.put(error)
            sub.close()

    # ------------------------------------------------ thread side (notifier, isotp)
    def _on_bus_error_threadside(self, error: BusError) -> None:
        call_in_loop(self._loop, self._handle_bus_error, error)

    def _on_isotp_error_threadside(self, error: Exception) -> None:
        call_in_loop(self._loop, self._handle_isotp_error, error)

    # ------------------------------------------------ loop side
    def _handle_bus_error(self, error: BusError) -> None:
        if self.state is ClientState.CLOSED:
            return
        self._counters.add("bus_errors")
        self._bus_fault = error
        self._fail_pending(error)
        self._terminate_subscriptions(error)

    def _handle_isotp_error(self, error: Exception) -> None:
        self._counters.add("isotp_errors")
        if self._uploader is not None:
            self._uploader.on_isotp_error(error)

    # ------------------------------------------------ from the receiver
    def _on_upload_result(self, verdict: codec.UploadResultFrame) -> None:
        if self._uploader is not None:
            self._uploader.on_verdict(verdict)

    def _on_telemetry(self, batch: TelemetryBatch) -> None:
        for sub in list(self._telemetry_subs):
            sub.put(batch)

    def _on_status(self, status: BoardStatus, restarted: bool) -> None:
        self._last_heartbeat = self._running_loop().time()
        self._bus_fault = None
        if restarted:
            reset = BoardReset(f"board {self.node_id} restarted: tables and state lost")
            for _, waiter in self._activation_waiters:
                if not waiter.done():
                    waiter.set_exception(reset)
            if self._uploader is not None:
                self._uploader.fail(reset)
        if self.state in (ClientState.CONNECTING, ClientState.LOST):
            self.state = ClientState.CONNECTED
            if self._connected is not None and not self._connected.done():
                self._connected.set_result(None)
        for bank, waiter in self._activation_waiters:
            if status.active_bank == bank and not status.activation_pending and (
                not waiter.done()
            ):
                waiter.set_result(None)
        for sub in list(self._status_subs):
            sub.put(status)
