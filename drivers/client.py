"""Asyncio client of one board: connect, upload and activate tables, commands, the f_alpha
set-point stream, status updates and telemetry batches.

Threading: python-can's notifier thread hands frames to :meth:`BoardClient._on_frame`,
which only appends to a deque and wakes the event loop; all decoding and state changes
happen on the loop. Tasks owned by the client: the set-point stream and the silence
supervisor, both cancelled and awaited by :meth:`BoardClient.close`.
"""

from __future__ import annotations

import asyncio
import collections
import contextlib
import enum
import math
import threading
from dataclasses import dataclass
from typing import Any, Self

import can
import isotp
import numpy as np
import numpy.typing as npt

from drivers.board_status import BoardStatus, ClientStats, Counters, UploadResult
from drivers.bus import CanTransport, IsoTpLink
from drivers.errors import (
    BoardError,
    BoardLost,
    BoardReset,
    BoardTimeout,
    BusError,
    CommandNacked,
    NotConnected,
    ProtocolError,
    UploadRejected,
)
from drivers.protocol import codec
from drivers.protocol import telemetry as telemetry_codec
from drivers.protocol.constants import (
    COMMAND_ACK_ID,
    COMMAND_ID,
    SETPOINT_ID,
    STATUS_ID,
    STATUS_MOTION_ID,
    STATUS_POSITION_ID,
    TABLE_BANKS,
    TELEMETRY_FD_ID,
    TELEMETRY_ID,
    UPLOAD_RESULT_ID,
    Command,
    CommandResult,
    FaultFlag,
    UploadStatus,
    frame_id,
    split_id,
)
from drivers.protocol.isotp_stack import ISOTP_TIMEOUT_S
from drivers.protocol.tables import encode_transfer, table_crc32, validate_codes
from drivers.stream import TelemetryBatch, TelemetryUnwrapper
from drivers.subscription import END, Subscription

__all__ = [
    "BoardClient",
    "BoardStatus",
    "ClientState",
    "ClientStats",
    "ClientTimeouts",
    "Subscription",
    "UploadResult",
]

# The board heartbeats at 20 Hz; 2 s is 40 periods, enough for a board still booting.
CONNECT_TIMEOUT_S = 2.0
# No STATUS for 20 heartbeat periods means the board is gone (tolerant of a loaded host).
BOARD_SILENT_TIMEOUT_S = 1.0
# The board acknowledges within one 10 ms control tick; 1 s covers a loaded machine.
COMMAND_ACK_TIMEOUT_S = 1.0
# Table upload: fixed allowance for the board's verdict plus a per-frame allowance (a
# Python ISO-TP stack moves a few thousand frames per second; 5 ms each is generous).
UPLOAD_BASE_TIMEOUT_S = 3.0
UPLOAD_PER_FRAME_TIMEOUT_S = 0.005
# A transfer cut short ends when the ISO-TP flow-control timeout (1 s) fires; the stack
# checks its timers between reads, late on a loaded machine: allow 5 s.
ISOTP_IDLE_TIMEOUT_S = 5.0
# A bank switch waits for the next cycle boundary: 10 s covers a whole cycle at 0.1 Hz.
ACTIVATION_TIMEOUT_S = 10.0
# Set-point period: five frames per 100 ms board watchdog, so one late frame never trips it.
SETPOINT_PERIOD_S = 0.02
# How often the supervisor looks for a silent board.
SUPERVISOR_PERIOD_S = 0.05
# A STATUS whose board time is this much earlier than the previous one means a restart.
RESET_DETECTION_S = 0.5


@dataclass(frozen=True)
class ClientTimeouts:
    """The client's timeouts [s]; defaults are the module constants (see their why).

    Raise them for a slow host (an unaccelerated VM), never to hide a board fault.
    """

    connect_s: float = CONNECT_TIMEOUT_S
    board_silent_s: float = BOARD_SILENT_TIMEOUT_S
    command_ack_s: float = COMMAND_ACK_TIMEOUT_S
    upload_base_s: float = UPLOAD_BASE_TIMEOUT_S
    upload_per_frame_s: float = UPLOAD_PER_FRAME_TIMEOUT_S
    activation_s: float = ACTIVATION_TIMEOUT_S
    isotp_s: float = ISOTP_TIMEOUT_S  # flow-control / consecutive-frame timeout

    def __post_init__(self) -> None:
        for name, value in vars(self).items():
            if not (isinstance(value, int | float) and math.isfinite(value) and value > 0):
                raise ProtocolError(f"timeout {name} must be a positive number, got {value!r}")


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
        self._status: BoardStatus | None = None
        self._motion: codec.StatusMotionFrame | None = None
        self._position: codec.StatusPositionFrame | None = None
        self._inbox: collections.deque[can.Message] = collections.deque()
        self._drain_scheduled = False
        self._wake_lock = threading.Lock()
        self._loop: asyncio.AbstractEventLoop | None = None
        self._counters = Counters()
        self._unwrapper = TelemetryUnwrapper(fd=fd)
        self._telemetry_subs: set[Subscription[TelemetryBatch]] = set()
        self._status_subs: set[Subscription[BoardStatus]] = set()
        self._acks: dict[int, asyncio.Future[codec.CommandAck]] = {}
        self._upload_future: asyncio.Future[codec.UploadResultFrame] | None = None
        self._activation_waiters: list[tuple[int, asyncio.Future[None]]] = []
        self._connected: asyncio.Future[None] | None = None
        self._token = 0
        self._frequency_hz = 0.0
        self._setpoint_sequence = 0
        self._wake: asyncio.Event | None = None
        self._tasks: list[asyncio.Task[None]] = []
        self._link: IsoTpLink | None = None
        self._upload_lock: asyncio.Lock | None = None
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
        self._wake = asyncio.Event()
        self._upload_lock = asyncio.Lock()
        self._connected = loop.create_future()
        self.transport.attach(self.node_id, self._on_frame, self._on_bus_error_threadside)
        self._link = self.transport.isotp_link(
            self.node_id, fd=self.fd, error_handler=self._on_isotp_error_threadside,
            timeout_s=self.timeouts.isotp_s,
        )
        self._tasks = [
            asyncio.create_task(self._stream_setpoints(), name=f"board{self.node_id}-setpoint"),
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
        if was_attached:
            self._frequency_hz = 0.0
            with contextlib.suppress(BusError):
                self._send_setpoint()  # leave the board commanded to stand still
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
            if self._link is not None:
                self.transport.release_link(self._link)
                self._link = None
        self._fail_pending(NotConnected("client closed"))
        for sub in list(self._telemetry_subs) + list(self._status_subs):
            sub.put(END)
            sub.close()

    # ---------------------------------------------------------------- public API
    @property
    def status(self) -> BoardStatus | None:
        """Latest heartbeat, None before the first one."""
        return self._status

    @property
    def stats(self) -> ClientStats:
        """Snapshot of the counters."""
        return ClientStats(**self._counters.values)

    @property
    def isotp_frames_sent(self) -> int:
        """Frames the table-transfer channel has sent since connect()."""
        return 0 if self._link is None else self._link.frames_sent

    @property
    def step_frequency_hz(self) -> float:
        return self._frequency_hz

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
        self._frequency_hz = float(hz)
        if self._wake is not None:
            self._wake.set()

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
        self._frequency_hz = 0.0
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
            status = self._status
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
            assert self._status is not None  # connected implies a heartbeat
            bank = 1 - self._status.active_bank
        return await self.upload_transfer(encode_transfer(checked, bank),
                                          expected_crc=table_crc32(checked))

    async def upload_transfer(self, payload: bytes, *,
                              expected_crc: int | None = None) -> UploadResult:
        """Send one raw transfer payload (``drivers.protocol.tables``) and await the verdict."""
        lock = self._upload_lock
        if lock is None:
            raise NotConnected("upload before connect()")
        async with lock:
            self._require_connected()
            link = self._link
            assert link is not None
            loop = self._running_loop()
            await self._wait_link_idle(link)
            future: asyncio.Future[codec.UploadResultFrame] = loop.create_future()
            self._upload_future = future
            frames_before = link.frames_sent
            started = loop.time()
            payload_per_frame = 63 if self.fd else 7
            timeout = self.timeouts.upload_base_s + self.timeouts.upload_per_frame_s * (
                len(payload) / payload_per_frame
            )
            try:
                try:
                    link.send(payload)
                except (RuntimeError, ValueError) as exc:
                    raise BusError(f"ISO-TP send failed: {exc}") from exc
                async with asyncio.timeout(timeout):
                    verdict = await future
            except TimeoutError as exc:
                if future.done() and not future.cancelled() and future.exception() is not None:
                    raise
                raise BoardTimeout(f"no upload verdict within {timeout:.1f} s") from exc
            finally:
                self._upload_future = None
            if verdict.status is not UploadStatus.ACCEPTED:
                raise UploadRejected(verdict.status)
            if expected_crc is not None and verdict.crc32 != expected_crc:
                raise UploadRejected(
                    UploadStatus.CRC_MISMATCH,
                    f"board stored CRC {verdict.crc32:#010x}, sent {expected_crc:#010x}",
                )
            return UploadResult(
                bank=verdict.bank, crc32=verdict.crc32,
                frames_sent=link.frames_sent - frames_before,
                duration_s=loop.time() - started, table_length=verdict.table_length,
            )

    # ---------------------------------------------------------------- internals
    async def _wait_link_idle(self, link: IsoTpLink) -> None:
        """Let a cut-short transfer (board reset, timeout) end before the next one starts,
        so its late errors and frames are not taken for the new transfer's."""
        try:
            async with asyncio.timeout(max(ISOTP_IDLE_TIMEOUT_S, 3 * self.timeouts.isotp_s)):
                while link.transmitting():  # noqa: ASYNC110 (state lives in the stack thread)
                    await asyncio.sleep(SUPERVISOR_PERIOD_S / 5)
        except TimeoutError as exc:
            raise BoardTimeout("the previous table transfer does not end") from exc
        await asyncio.sleep(0)  # run the error callbacks the old transfer left behind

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

    def _send_setpoint(self) -> None:
        frame = codec.make_setpoint(self._frequency_hz, self._setpoint_sequence)
        self._send(SETPOINT_ID, codec.encode_setpoint(frame))
        self._setpoint_sequence = (self._setpoint_sequence + 1) & 0xFF
        self._counters.add("setpoints_sent")

    async def _command(self, command: Command, argument: int = 0, *,
                       allow_lost: bool = False) -> codec.CommandAck:
        if not (allow_lost and self.state is ClientState.LOST):
            self._require_connected()
        loop = self._running_loop()
        self._token = (self._token + 1) & 0xFF
        token = self._token
        future: asyncio.Future[codec.CommandAck] = loop.create_future()
        self._acks[token] = future
        try:
            self._send(COMMAND_ID, codec.encode_command(
                codec.make_command(command, token, argument)))
            try:
                async with asyncio.timeout(self.timeouts.command_ack_s):
                    ack = await future
            except TimeoutError as exc:
                if future.done() and not future.cancelled() and future.exception() is not None:
                    raise
                raise BoardTimeout(
                    f"{command.name}: no acknowledgement within {self.timeouts.command_ack_s} s"
                ) from exc
        finally:
            self._acks.pop(token, None)
        if ack.result is not CommandResult.OK:
            raise CommandNacked(command.name, ack.result)
        return ack

    async def _stream_setpoints(self) -> None:
        wake = self._wake
        assert wake is not None
        while True:
            try:
                self._send_setpoint()
            except BusError as exc:
                self._handle_bus_error(exc)
            wake.clear()
            try:
                async with asyncio.timeout(self.setpoint_period_s):
                    await wake.wait()
            except TimeoutError:
                pass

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
        futures: list[asyncio.Future[Any]] = [*self._acks.values()]
        futures += [w for _, w in self._activation_waiters]
        if self._upload_future is not None:
            futures.append(self._upload_future)
        if self._connected is not None:
            futures.append(self._connected)
        for future in futures:
            if not future.done():
                future.set_exception(error)
                future.exception()  # retrieved here: an abandoned waiter is no warning

    def _terminate_subscriptions(self, error: BoardError) -> None:
        for sub in list(self._telemetry_subs) + list(self._status_subs):
            sub.put(error)
            sub.close()

    # ------------------------------------------------ thread side (notifier, isotp)
    def _call_in_loop(self, callback: Any, *args: Any) -> None:
        loop = self._loop
        if loop is None or loop.is_closed():
            return
        with contextlib.suppress(RuntimeError):  # loop closed between check and call
            loop.call_soon_threadsafe(callback, *args)

    def _on_frame(self, msg: can.Message) -> None:
        self._inbox.append(msg)
        with self._wake_lock:
            if self._drain_scheduled:
                return
            self._drain_scheduled = True
        self._call_in_loop(self._drain)

    def _on_bus_error_threadside(self, error: BusError) -> None:
        self._call_in_loop(self._handle_bus_error, error)

    def _on_isotp_error_threadside(self, error: Exception) -> None:
        self._call_in_loop(self._handle_isotp_error, error)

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
        future = self._upload_future
        if isinstance(error, isotp.FlowControlTimeoutError) and future is not None and (
            not future.done()
        ):
            future.set_exception(BoardTimeout(f"table upload: board stopped answering ({error})"))

    def _drain(self) -> None:
        with self._wake_lock:
            self._drain_scheduled = False
        if self.state is ClientState.CLOSED:
            self._inbox.clear()
            return
        classic: list[bytearray] = []
        fd: list[bytearray] = []
        while self._inbox:
            msg = self._inbox.popleft()
            base, _ = split_id(msg.arbitration_id)
            try:
                if base == TELEMETRY_ID:
                    classic.append(msg.data)
                elif base == TELEMETRY_FD_ID:
                    fd.append(msg.data)
                elif base in (STATUS_POSITION_ID, STATUS_MOTION_ID, STATUS_ID) and (
                    classic or fd
                ):
                    # keep bus order: telemetry received before a heartbeat is unwrapped
                    # before that heartbeat may re-anchor the stream
                    self._inbox.appendleft(msg)
                    self._flush_telemetry(classic, fd)
                    classic, fd = [], []
                elif base == STATUS_POSITION_ID:
                    self._position = codec.decode_status_position(msg.data)
                elif base == STATUS_MOTION_ID:
                    self._motion = codec.decode_status_motion(msg.data)
                elif base == STATUS_ID:
                    self._on_status(codec.decode_status(msg.data))
                elif base == COMMAND_ACK_ID:
                    ack = codec.decode_command_ack(msg.data)
                    future = self._acks.get(ack.token)
                    if future is not None and not future.done():
                        future.set_result(ack)
                elif base == UPLOAD_RESULT_ID:
                    verdict = codec.decode_upload_result(msg.data)
                    upload = self._upload_future
                    if upload is not None and not upload.done():
                        upload.set_result(verdict)
                else:
                    raise ProtocolError(f"unknown frame id {msg.arbitration_id:#x}")
            except ProtocolError:
                self._counters.add("malformed_frames")
        self._flush_telemetry(classic, fd)

    def _flush_telemetry(self, classic: list[bytearray], fd: list[bytearray]) -> None:
        if classic:
            self._on_telemetry(telemetry_codec.decode_classic(classic), len(classic))
        if fd:
            self._on_telemetry(telemetry_codec.decode_fd(fd), len(fd))

    def _on_telemetry(self, raw: telemetry_codec.RawTelemetry, frame_count: int) -> None:
        self._counters.add("telemetry_frames", frame_count)
        self._counters.add("malformed_frames", raw.malformed)
        resyncs = self._unwrapper.resyncs
        batch = self._unwrapper.feed(raw)
        self._counters.add("resyncs", self._unwrapper.resyncs - resyncs)
        if batch is None:
            return
        self._counters.add("samples_received", len(batch))
        self._counters.add("samples_lost", batch.lost)
        for sub in list(self._telemetry_subs):
            sub.put(batch)

    def _on_status(self, frame: codec.StatusFrame) -> None:
        motion, position = self._motion, self._position
        if motion is None or position is None:
            return  # the first heartbeat is complete only once its parts have arrived
        status = BoardStatus(
            state=frame.state, fault_flags=frame.fault_flags, active_bank=frame.active_bank,
            activation_pending=frame.activation_pending, banks_valid=frame.banks_valid,
            table_crc=frame.table_crc, alpha_rad=motion.alpha_rad,
            step_frequency_hz=motion.step_frequency_hz,
            position_counts=position.position_counts, time=position.board_time_s,
            malformed_frames=frame.malformed_frames,
        )
        previous = self._status
        self._status = status
        self._counters.add("status_frames")
        self._last_heartbeat = self._running_loop().time()
        self._bus_fault = None
        restarted = previous is not None and (
            status.time < previous.time - RESET_DETECTION_S
            or (FaultFlag.POWER_ON in status.fault_flags
                and FaultFlag.POWER_ON not in previous.fault_flags)
        )
        if restarted:
            self._counters.add("board_resets")
            self._unwrapper.reset()
            reset = BoardReset(f"board {self.node_id} restarted: tables and state lost")
            futures: list[asyncio.Future[Any]] = [w for _, w in self._activation_waiters]
            if self._upload_future is not None:
                futures.append(self._upload_future)
            for future in futures:
                if not future.done():
                    future.set_exception(reset)
        self._unwrapper.note_status(status.time, status.alpha_rad, status.position_counts)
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

