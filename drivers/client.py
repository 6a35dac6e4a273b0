"""Asyncio client of one board: connect, upload tables into banks, select the banks the
board blends, commands, timed motion (the board's queue), status updates and telemetry.

The client owns the lifecycle, the public API and the reactions to heartbeats (connected,
lost, restarted, e-stopped, running a selection it did not activate); its parts:
:mod:`drivers.receiver` decodes what the board sends (frames handed over by python-can's
notifier thread, decoded on the loop), :mod:`drivers.control` sends commands, selections
(:mod:`drivers.motion_feed` keeps the board's motion queue ahead of its clock),
:mod:`drivers.upload` transfers tables over ISO-TP,
:mod:`drivers.heartbeat_watch` waits for the heartbeats that confirm uploads and
selections, :mod:`drivers.timeouts` names every timeout. All state changes happen on the
loop. Tasks owned by the client: the motion feeder and the silence supervisor, both
cancelled and awaited by :meth:`BoardClient.close`. A board of another protocol version is
refused at connect (:class:`BoardProtocolMismatch`).

Integrity (PROTOCOL.md, "Integrity"): an upload counts once a heartbeat shows the bank
holding it; a selection once a heartbeat shows it running with the selection CRC the
client computed. From then on every heartbeat must report that CRC: another one raises
:class:`TableMismatch` into the telemetry iterators and pending calls. A board e-stop latch
raises :class:`BoardEStopped` the same way, within one heartbeat; the client never clears
it on its own.
"""

from __future__ import annotations

import asyncio
import collections
import contextlib
import enum
import logging
import math
from dataclasses import dataclass
from typing import Self

import can
import numpy as np
import numpy.typing as npt

from piezo_ilc.drivers.board_status import (
    BoardStatus,
    ClientStats,
    ControlledStop,
    Counters,
    SelectionResult,
    UploadResult,
)
from piezo_ilc.drivers.bus import CanTransport
from piezo_ilc.drivers.control import CommandChannel
from piezo_ilc.drivers.errors import (
    BoardError,
    BoardEStopped,
    BoardLost,
    BoardProtocolMismatch,
    BoardReset,
    BoardTimeout,
    BusError,
    CommandNacked,
    NotConnected,
    ProtocolError,
    TableMismatch,
)
from piezo_ilc.drivers.heartbeat_watch import HeartbeatWatch
from piezo_ilc.drivers.motion_feed import (
    DEFAULT_LEAD_S,
    FeedStats,
    MotionFeeder,
    TimedSegment,
    TrackedTarget,
)
from piezo_ilc.drivers.protocol import codec
from piezo_ilc.drivers.protocol.constants import (
    ALPHA_SCALE_RAD,
    COMMAND_ID,
    DEFAULT_DECELERATION_HZ_PER_S,
    HOLD_ID,
    MOTION_CONFIG_ID,
    PROTOCOL_VERSION,
    SAMPLE_RATE_HZ,
    TABLE_BANKS,
    Command,
    CommandResult,
    HoldMode,
    frame_id,
)
from piezo_ilc.drivers.protocol.selection import (
    BankContent,
    next_cycle_boundary,
    selection_crc,
)
from piezo_ilc.drivers.protocol.tables import (
    HEADER_SIZE,
    encode_transfer,
    knot_code,
    peek_header,
    table_crc32,
    validate_codes,
)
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
    SUPERVISOR_PERIOD_S,
    UPLOAD_BASE_TIMEOUT_S,
    UPLOAD_CONFIRM_TIMEOUT_S,
    UPLOAD_PER_FRAME_TIMEOUT_S,
    ClientTimeouts,
)
from piezo_ilc.drivers.upload import PlannedUpload, TableUploader

__all__ = [  # the named timeouts (drivers.timeouts) are re-exported, as before the split
    "ACTIVATION_TIMEOUT_S", "BOARD_SILENT_TIMEOUT_S", "COMMAND_ACK_TIMEOUT_S",
    "CONNECT_TIMEOUT_S", "ISOTP_IDLE_TIMEOUT_S", "RESET_DETECTION_S",
    "SUPERVISOR_PERIOD_S", "UPLOAD_BASE_TIMEOUT_S", "UPLOAD_CONFIRM_TIMEOUT_S",
    "UPLOAD_PER_FRAME_TIMEOUT_S",
    "BoardClient", "BoardStatus", "ClientState", "ClientStats", "ClientTimeouts",
    "SelectionResult", "Subscription", "UploadResult",
]

log = logging.getLogger(__name__)
TWO_PI = 2.0 * math.pi
# Controlled stops remembered (a window is judged against those of its own span).
CONTROLLED_STOPS_KEPT = 64


class ClientState(enum.Enum):
    CREATED = "created"
    CONNECTING = "connecting"
    CONNECTED = "connected"
    LOST = "lost"  # heartbeat silent; back to CONNECTED when it resumes
    CLOSED = "closed"


# A SELECT naming an angle at least this far ahead of the board's (in the direction of the
# walk) must take over at or beyond it to count as this client's: a twelfth of a cycle, more
# than a board holding on its encoder corrects in a heartbeat.
SELECT_AHEAD_CHECKED_RAD = 0.5


@dataclass(frozen=True)
class _Selecting:
    """A SELECT this client is waiting on: a heartbeat showing its CRC is this client's
    selection only when the board took over *this* request (its token) at or beyond the
    angle it named; the same tables taken over earlier (a replayed or forged SELECT of
    them, say mid-window) are a selection this client did not activate."""

    crc: int
    token: int
    alpha_rad: float | None  # the angle named, when it was well ahead of the board's
    direction: int  # of the walk when it was sent

    @classmethod
    def of(cls, crc: int, token: int, alpha_rad: float | None,
           status: BoardStatus | None) -> _Selecting:
        direction = 0 if status is None else int(np.sign(status.step_frequency_hz))
        if alpha_rad is None or status is None or direction == 0 or (
                direction * (alpha_rad - status.alpha_rad) < SELECT_AHEAD_CHECKED_RAD):
            # at once, or nearly: where it took over says nothing (a board holding on its
            # encoder may step back past the angle before it switches)
            return cls(crc, token, None, direction)
        return cls(crc, token, alpha_rad, direction)

    def took_over(self, status: BoardStatus) -> bool:
        detail = status.selection_status
        if status.selection_crc != self.crc or detail.pending or detail.token != self.token:
            return False
        if self.alpha_rad is None or int(np.sign(status.step_frequency_hz)) != self.direction:
            # no angle to hold it to, or the board no longer walks the way it did when the
            # SELECT went out: stopped, it switches at once; reversed, it may reach the
            # angle from the other side (moves and holds in operation do both)
            return True
        return self.direction * (detail.alpha_rad - self.alpha_rad) >= -ALPHA_SCALE_RAD


class BoardClient:
    """Host side of one board on a :class:`~drivers.bus.CanTransport`."""

    def __init__(self, transport: CanTransport, node_id: int, *, fd: bool = False,
                 lead_s: float = DEFAULT_LEAD_S,
                 motion_config: codec.MotionConfigFrame | None = None,
                 timeouts: ClientTimeouts | None = None) -> None:
        """``lead_s``: how far ahead of the board's clock motion is queued;
        ``motion_config``: the board's controlled-stop deceleration and host liveness
        timeout, sent at connect (None: the board keeps its own)."""
        frame_id(0, node_id)
        self.transport = transport
        self.node_id = node_id
        self.fd = fd
        self.motion_config = motion_config
        self.timeouts = timeouts or ClientTimeouts()
        self.state = ClientState.CREATED
        self._loop: asyncio.AbstractEventLoop | None = None
        self._counters = Counters()
        self._uploader: TableUploader | None = None  # created by connect()
        self._telemetry_subs: set[Subscription[TelemetryBatch]] = set()
        self._status_subs: set[Subscription[BoardStatus]] = set()
        self._watch = HeartbeatWatch()
        self._connected: asyncio.Future[None] | None = None
        self._commands = CommandChannel(self._send, ack_timeout_s=self.timeouts.command_ack_s)
        self._receiver = FrameReceiver(
            self._counters, fd=fd, on_status=self._on_status, on_telemetry=self._on_telemetry,
            on_ack=self._commands.on_ack, on_upload_result=self._on_upload_result,
        )
        self._feeder = MotionFeeder(self._send, self._receiver.clock, lead_s=lead_s,
                                    on_bus_error=self._handle_bus_error)
        self._tasks: list[asyncio.Task[None]] = []
        self._last_heartbeat = 0.0
        self._bus_fault: BusError | None = None
        # integrity: what this client put in each bank, the selection CRC it activated
        # (None: it has not selected yet), the one it is selecting, and what it last saw
        self._bank_records: list[BankContent | None] = [None] * TABLE_BANKS
        self._expected_crc: int | None = None
        self._selecting: _Selecting | None = None
        # a selection sent whose wait was given up (cancelled, timed out): the board may
        # still take it over at its angle, and then runs what this client activated (its
        # token, at or beyond its angle: the same tables selected by another's SELECT are not)
        self._abandoned: _Selecting | None = None
        self._select_lock = asyncio.Lock()
        self._table_mismatch: TableMismatch | None = None
        self._estop_latched = False
        self._previous_status: BoardStatus | None = None
        self.controlled_stops: collections.deque[ControlledStop] = collections.deque(
            maxlen=CONTROLLED_STOPS_KEPT)
        """Stops the board made on its own (underrun, host timeout), newest last."""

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
        self._connected = loop.create_future()
        self._receiver.start(loop)
        self.transport.attach(self.node_id, self._receiver.on_frame,
                              self._on_bus_error_threadside)
        link = self.transport.isotp_link(
            self.node_id, fd=self.fd, error_handler=self._on_isotp_error_threadside,
            timeout_s=self.timeouts.isotp_s,
        )
        self._uploader = TableUploader(
            link, self._watch, self._counters, fd=self.fd,
            base_timeout_s=self.timeouts.upload_base_s,
            per_frame_timeout_s=self.timeouts.upload_per_frame_s,
            isotp_timeout_s=self.timeouts.isotp_s,
            confirm_timeout_s=self.timeouts.upload_confirm_s,
            require_connected=self._require_connected,
        )
        self._tasks = [
            asyncio.create_task(self._feeder.run(), name=f"board{self.node_id}-motion"),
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
        """Stop the tasks, detach from the bus (idempotent).

        A board still walking is sent STOP (its controlled stop); otherwise the board's
        liveness timeout would stop it.
        """
        if self.state is ClientState.CLOSED:
            return
        was_attached = self.state is not ClientState.CREATED
        self.state = ClientState.CLOSED
        self._receiver.close()
        if was_attached and (self._feeder.walk_hz is not None or len(self._feeder.plan)):
            self._feeder.forget()
            with contextlib.suppress(BusError, ProtocolError):  # leave the board at rest
                self._send(COMMAND_ID, codec.encode_command(codec.make_command(Command.STOP, 0)))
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
        """f_alpha the host commanded (a walk's f, or where the queued motion ends)."""
        return self._feeder.commanded_hz()

    @property
    def motion_stats(self) -> FeedStats:
        """What the motion feeder saw: segments sent, smallest lead, largest host gap."""
        return self._feeder.stats

    @property
    def lead_s(self) -> float:
        return self._feeder.lead_s

    def board_time_now(self) -> float:
        """The board's clock now [s], estimated from telemetry (ProtocolError before)."""
        return self._receiver.clock.now() / SAMPLE_RATE_HZ

    def queue_lead_s(self) -> float:
        """How far ahead of the board's clock the queued motion reaches (host's mirror)."""
        return self._feeder.lead_now_s()

    def planned_frequency_at(self, board_time_s: float) -> float:
        """f_alpha the queued motion runs at ``board_time_s`` (host's mirror)."""
        return self._feeder.plan.frequency_at(board_time_s * SAMPLE_RATE_HZ)

    @property
    def expected_selection_crc(self) -> int | None:
        """The selection CRC this client activated last (every heartbeat is checked
        against it), None before its first selection or after a board restart."""
        return self._expected_crc

    @property
    def table_mismatch(self) -> TableMismatch | None:
        """The mismatch the latest heartbeat shows, None when it reports the CRC expected."""
        return self._table_mismatch

    @property
    def estopped(self) -> bool:
        """The latest heartbeat shows the board's e-stop latch set."""
        return self._estop_latched

    def status_updates(self) -> Subscription[BoardStatus]:
        """Async iterator of every heartbeat from now on (ends with BoardLost, not with an
        e-stop or a mismatch: the statuses show those)."""
        self._require_open()
        return Subscription(self._status_subs, self._counters)

    def telemetry(self) -> Subscription[TelemetryBatch]:
        """Async iterator of telemetry batches from now on.

        Raises BoardLost / BoardReset / BusError, TableMismatch (also at once when the
        latest heartbeat already shows one) and BoardEStopped, each ending the iteration.
        """
        self._require_open()
        sub: Subscription[TelemetryBatch] = Subscription(self._telemetry_subs, self._counters)
        if self._table_mismatch is not None:
            sub.put(self._table_mismatch)
        return sub

    def set_step_frequency(self, hz: float, at_time_s: float | None = None) -> float | None:
        """Walk at f_alpha ``hz`` from ``lead_s`` ahead of the board's clock on (0: stand
        there), or from board time ``at_time_s`` if that is still ahead; the queue is kept
        topped up while the walk goes on. The board time [s] it takes effect (None:
        nothing was queued, the board's clock is not known yet)."""
        codec.make_segment(0, 1, hz)  # validation: finite, within range (ProtocolError)
        self._require_open()
        if hz == 0.0 and not self._receiver.clock.known:
            self._feeder.forget()  # nothing can be queued yet, so nothing walks
            return None
        at_tick = None if at_time_s is None else round(at_time_s * SAMPLE_RATE_HZ)
        return self._feeder.walk(hz, at_tick) / SAMPLE_RATE_HZ

    def queue_motion(self, segments: list[TimedSegment],
                     start_time_s: float | None = None, *, streamed: bool = False,
                     track: TrackedTarget | None = None) -> float:
        """Queue a finite motion (f linear in each segment, from the plan's f at its
        start) from ``start_time_s`` on the board's clock (None: ``lead_s`` ahead); the
        board time it starts. It replaces what was queued from that time on.
        ``streamed``: sent ``lead`` ahead as it goes (a jog), not whole (a move);
        ``track``: the board's own loop tracks it onto that target (HOLD, mode TRACK)."""
        self._require_connected()
        start = None if start_time_s is None else round(start_time_s * SAMPLE_RATE_HZ)
        return self._feeder.queue(segments, start, streamed=streamed,
                                  track=track) / SAMPLE_RATE_HZ

    def set_hold(self, target_counts: int, counts_per_cycle: int, *, mode: HoldMode,
                 gain_per_s: int, max_correction_hz: float) -> None:
        """The board's position hold on its encoder (PROTOCOL.md, "Position hold")."""
        frame = codec.make_hold(target_counts, counts_per_cycle, gain_per_s, mode,
                                max_correction_hz)
        self._require_connected()
        self._send(HOLD_ID, codec.encode_hold(frame))

    def hold_off(self) -> None:
        self.set_hold(0, 1, mode=HoldMode.OFF, gain_per_s=0, max_correction_hz=0.0)

    async def enable(self) -> None:
        await self._command(Command.ENABLE)

    async def disable(self) -> None:
        self._feeder.forget()
        await self._command(Command.DISABLE)

    async def stop(self) -> None:
        """A controlled stop now: the board replaces its queue by a ramp of f_alpha to 0
        at its deceleration, clamps held, the position hold off."""
        decel = (DEFAULT_DECELERATION_HZ_PER_S if self.motion_config is None
                 else self.motion_config.deceleration_hz_per_s)
        self._feeder.stopping(decel)
        await self._command(Command.STOP)

    def estop_now(self) -> asyncio.Future[codec.CommandAck]:
        """Emergency stop, sent before this returns: the ESTOP frame goes straight to the
        bus (no queue, no lock of the client; only the transport's per-frame send lock).

        Call it on the client's event loop; nothing is awaited. The set-point stream is
        set to 0 as well. Returns the future of the board's COMMAND_ACK (BoardTimeout after
        the acknowledgement timeout); awaiting it is optional. Works on a silent board too.
        The board clears its motion queue; so does the client's mirror of it.
        """
        if self._loop is None or self.state is ClientState.CLOSED:
            raise NotConnected(f"e-stop in client state {self.state.value}")
        future = self._commands.send_now(Command.ESTOP)
        self._feeder.forget()
        return future

    async def estop(self) -> None:
        """Emergency stop (:meth:`estop_now`) and wait for the board's acknowledgement."""
        ack = await self.estop_now()
        if ack.result is not CommandResult.OK:
            raise CommandNacked(Command.ESTOP.name, ack.result)

    async def zero_position(self) -> None:
        await self._command(Command.ZERO_POSITION)

    async def clear_fault(self) -> None:
        """Clear the board's latched faults (the e-stop included): an explicit call only."""
        await self._command(Command.CLEAR_FAULT)

    def free_banks(self) -> list[int]:
        """Banks neither in the running nor in the pending selection (latest heartbeat),
        the one after the running low bank first: where the next upload may go."""
        status = self._receiver.status
        if status is None:
            raise NotConnected("no heartbeat yet")
        taken = set(status.selection or ())
        if status.selection_pending and status.selection_status.selection is not None:
            taken |= set(status.selection_status.selection)
        low = status.selection[0] if status.selection else 0
        order = [(low + step) % TABLE_BANKS for step in range(1, TABLE_BANKS + 1)]
        return [bank for bank in order if bank not in taken]

    async def upload_table(self, codes: npt.NDArray[np.int16], *, bank: int,
                           knot_hz: float | None = None) -> UploadResult:
        """Upload (4, L) int16 DAC codes into ``bank`` with its knot frequency [Hz] (None:
        no knot, a table for any f); return once a heartbeat shows the bank holding it.

        Raises UploadRejected (the board's status and CRC), UploadNotConfirmed (ACCEPTED,
        but the heartbeat shows something else), BoardTimeout, BoardReset, BoardLost,
        BoardEStopped, TableMismatch; ProtocolError for bad arguments (nothing sent).
        """
        checked = validate_codes(codes)
        if bank not in range(TABLE_BANKS):
            raise ProtocolError(f"bank {bank} outside 0..{TABLE_BANKS - 1}")
        payload = encode_transfer(checked, bank, knot_hz=knot_hz)
        planned = PlannedUpload(bank, table_crc32(checked), knot_code(knot_hz),
                                int(checked.shape[1]))
        return await self._upload(payload, planned)

    async def upload_transfer(self, payload: bytes) -> UploadResult:
        """Send one raw transfer payload (``drivers.protocol.tables``); the confirmation
        expects what its header claims."""
        header = peek_header(payload)
        if header is None or len(payload) < HEADER_SIZE:
            raise ProtocolError("payload without a transfer header")
        bank, length = header
        planned = PlannedUpload(bank, int.from_bytes(payload[12:16], "little"),
                                int.from_bytes(payload[16:20], "little"), length)
        return await self._upload(payload, planned)

    async def select_banks(self, low: int, high: int, *, switch_alpha_rad: float | None = None,
                           timeout_s: float | None = None) -> SelectionResult:
        """Make the board run the blend of banks ``low`` and ``high`` (the same bank twice:
        that bank alone), from ``switch_alpha_rad`` on (unwrapped α; None: the next
        multiple of 2π in the direction of motion; a board not walking switches at once).

        Returns once a heartbeat shows the selection running with the selection CRC this
        client computed from what it uploaded (SelectionResult.switch_alpha_rad: where it
        took over); from then on every heartbeat is checked against that CRC. Waits up
        to ``timeout_s`` (default: the time f_alpha needs to reach the angle plus
        ``timeouts.activation_s``). Raises CommandNacked (NO_TABLE, BAD_BANK,
        BAD_SELECTION), TableMismatch, BoardTimeout, BoardLost, BoardEStopped.
        """
        codec.make_select(low, high, 0, switch_alpha_rad)  # validation before anything is sent
        self._require_connected()
        loop = self._running_loop()
        selection = (low, high)
        expected = selection_crc(self._content(low), self._content(high))
        async with self._select_lock:
            self._require_connected()
            token, acknowledged = self._commands.open_select()
            frame = codec.make_select(low, high, token, switch_alpha_rad)

            def running(status: BoardStatus, _fresh: frozenset[int]) -> bool:
                detail = status.selection_status
                if status.selection != selection or detail.pending or detail.token != token:
                    return False
                if status.selection_crc != expected:
                    raise TableMismatch(expected, status.selection_crc, status.selection)
                return True

            shown = self._watch.arm(running)
            selecting = _Selecting.of(expected, token, switch_alpha_rad, self._receiver.status)
            self._selecting = selecting
            started = loop.time()
            confirmed = False
            try:
                await self._commands.select(frame, acknowledged)
                limit = self._switch_timeout(switch_alpha_rad) if timeout_s is None else timeout_s
                try:
                    async with asyncio.timeout(limit):
                        status = await shown
                except TimeoutError as exc:
                    if shown.done() and not shown.cancelled() and shown.exception() is not None:
                        raise
                    raise BoardTimeout(
                        f"selection {selection} not running after {limit:.1f} s") from exc
                confirmed = True
            finally:
                self._watch.disarm(shown)
                self._selecting = None
                self._abandoned = None if confirmed else selecting
            self._expected_crc = expected
            self._table_mismatch = None
            return SelectionResult(
                selection=selection, crc32=status.selection_crc, token=token,
                switch_alpha_rad=status.selection_status.alpha_rad,
                requested_alpha_rad=switch_alpha_rad, duration_s=loop.time() - started,
            )

    # ------------------------------------------------ compatibility (the daemon of today)
    async def upload_tables(self, codes: npt.NDArray[np.int16],
                            bank: int | None = None) -> UploadResult:
        """Upload a table without a knot into ``bank`` (default: the first free bank).
        Compatibility for callers of the one-table protocol; prefer upload_table()."""
        self._require_connected()
        return await self.upload_table(codes, bank=self.free_banks()[0] if bank is None else bank)

    async def activate_bank(self, bank: int) -> None:
        """Run ``bank`` alone from the next cycle boundary (at once when not walking).
        Compatibility for callers of the one-table protocol; prefer select_banks()."""
        if bank not in range(TABLE_BANKS):
            raise ProtocolError(f"bank {bank} outside 0..{TABLE_BANKS - 1}")
        await self.select_banks(bank, bank)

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

    async def _upload(self, payload: bytes, planned: PlannedUpload) -> UploadResult:
        if self._uploader is None:
            raise NotConnected("upload before connect()")
        result = await self._uploader.transfer(payload, planned)
        self._bank_records[planned.bank] = BankContent(planned.crc32, planned.knot_code)
        return result

    def _content(self, bank: int) -> BankContent:
        """What ``bank`` holds for the expected selection CRC: this client's confirmed
        upload, else the board's report (a bank this client never wrote)."""
        record = self._bank_records[bank]
        if record is not None:
            return record
        status = self._receiver.status
        content = None if status is None else status.banks[bank].content
        return content if content is not None else BankContent(0, 0)

    def _switch_timeout(self, switch_alpha_rad: float | None) -> float:
        """How long a selection may take to run: f_alpha's time to the angle + margin."""
        status = self._receiver.status
        margin = self.timeouts.activation_s
        if status is None or status.step_frequency_hz == 0.0:
            return margin
        direction = 1 if status.step_frequency_hz > 0 else -1
        target = switch_alpha_rad
        if target is None:
            alpha_raw = round(status.alpha_rad / ALPHA_SCALE_RAD)
            target = next_cycle_boundary(alpha_raw, direction) * ALPHA_SCALE_RAD
        travel = max(0.0, (target - status.alpha_rad) * direction)
        return travel / (TWO_PI * abs(status.step_frequency_hz)) + margin

    async def _supervise(self) -> None:
        loop = self._running_loop()
        while True:
            asleep = loop.time()
            await asyncio.sleep(SUPERVISOR_PERIOD_S)
            if loop.time() - asleep > 2 * SUPERVISOR_PERIOD_S:
                # the host's own loop stalled: what the board sent meanwhile waits in the
                # receiver's inbox; judge the silence once that has been read
                await asyncio.sleep(0)
                continue
            silent_s = loop.time() - self._last_heartbeat
            if self.state is ClientState.CONNECTED and silent_s > self.timeouts.board_silent_s:
                self.state = ClientState.LOST
                lost = BoardLost(
                    f"board {self.node_id}: no heartbeat for {self.timeouts.board_silent_s} s"
                )
                self._fail_pending(lost)
                self._terminate_subscriptions(lost)

    def _fail_pending(self, error: BoardError, *, spare_rest_commands: bool = False) -> None:
        """End every pending call with ``error`` (commands that bring the board to rest
        are spared when ``spare_rest_commands``: their acknowledgement still counts)."""
        self._commands.fail(error, spare_rest_commands=spare_rest_commands)
        self._watch.fail(error)
        if self._connected is not None and not self._connected.done():
            self._connected.set_exception(error)
            self._connected.exception()  # retrieved here: an abandoned waiter is no warning
        if self._uploader is not None:
            self._uploader.fail(error)

    def _terminate_subscriptions(self, error: BoardError) -> None:
        for sub in list(self._telemetry_subs) + list(self._status_subs):
            sub.put(error)
            sub.close()

    def _terminate_telemetry(self, error: BoardError) -> None:
        for sub in list(self._telemetry_subs):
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
    def _on_upload_result(self, verdict: codec.UploadResultFrame, arrived_ns: int) -> None:
        if self._uploader is not None:
            self._uploader.on_verdict(verdict, arrived_ns)

    def _on_telemetry(self, batch: TelemetryBatch) -> None:
        for sub in list(self._telemetry_subs):
            sub.put(batch)

    def _check_queue(self, previous: BoardStatus | None, status: BoardStatus) -> None:
        """Note the controlled stops the board's queue counters show since ``previous``."""
        if previous is None or previous.queue is None or status.queue is None:
            return
        for cause, before, now in (
                ("underrun", previous.queue.underruns, status.queue.underruns),
                ("host timeout", previous.queue.host_timeouts, status.queue.host_timeouts)):
            if (now - before) % 256:
                self.controlled_stops.append(ControlledStop(cause, previous.time, status.time))
                decel = (DEFAULT_DECELERATION_HZ_PER_S if self.motion_config is None
                         else self.motion_config.deceleration_hz_per_s)
                self._feeder.board_stopped(round(previous.time * SAMPLE_RATE_HZ), decel)
                log.warning("board made a controlled stop", extra={
                    "node_id": self.node_id, "cause": cause, "board_time_s": status.time})

    def _on_status(self, status: BoardStatus, restarted: bool) -> None:
        previous = self._previous_status
        self._previous_status = status
        self._last_heartbeat = self._running_loop().time()
        self._bus_fault = None
        if restarted:
            self._on_restart()
        if self.state is ClientState.CONNECTING and (
                status.queue is None or status.queue.protocol_version != PROTOCOL_VERSION):
            self._protocol_mismatch(status)  # refused at connect; later heartbeats are judged
            return
        if self.state in (ClientState.CONNECTING, ClientState.LOST):
            if self.state is ClientState.CONNECTING and self.motion_config is not None:
                self._send(MOTION_CONFIG_ID, codec.encode_motion_config(self.motion_config))
            self.state = ClientState.CONNECTED
            if self._connected is not None and not self._connected.done():
                self._connected.set_result(None)
        self._check_estop(status)
        self._check_selection(status)
        self._check_queue(previous, status)
        self._watch.feed(status, self._receiver.fresh_banks)
        for sub in list(self._status_subs):
            sub.put(status)

    def _protocol_mismatch(self, status: BoardStatus) -> None:
        version = 2 if status.queue is None else status.queue.protocol_version
        error = BoardProtocolMismatch(
            f"board {self.node_id} speaks protocol version {version} (its heartbeat "
            + ("has no QUEUE_STATUS" if status.queue is None else "says so")
            + f"); this host speaks version {PROTOCOL_VERSION}: update the board's firmware "
            "or use a piezo-ilc release for that version")
        if self._connected is not None and not self._connected.done():
            self._connected.set_exception(error)
            self._connected.exception()

    def _on_restart(self) -> None:
        """The board restarted: its tables, selection, state and queue are gone."""
        log.warning("board restarted", extra={"node_id": self.node_id})
        self._feeder.forget()
        if self.motion_config is not None:
            with contextlib.suppress(BusError):
                self._send(MOTION_CONFIG_ID, codec.encode_motion_config(self.motion_config))
        reset = BoardReset(f"board {self.node_id} restarted: tables and state lost")
        self._bank_records = [None] * TABLE_BANKS
        self._expected_crc, self._abandoned, self._table_mismatch = None, None, None
        self._fail_pending(reset, spare_rest_commands=True)
        self._terminate_telemetry(reset)

    def _check_estop(self, status: BoardStatus) -> None:
        latched = status.estopped
        if latched and not self._estop_latched:
            self._counters.add("estops_seen")
            log.warning("board e-stop latched", extra={
                "node_id": self.node_id, "fault_flags": int(status.fault_flags),
                "board_state": status.state.name})
            error = BoardEStopped(
                f"board {self.node_id} e-stopped (state {status.state.name}, faults "
                f"{status.fault_flags!r}); outputs at 0 V until an explicit clear_fault()",
                fault_flags=int(status.fault_flags))
            self._fail_pending(error, spare_rest_commands=True)
            self._terminate_telemetry(error)
        self._estop_latched = latched

    def _check_selection(self, status: BoardStatus) -> None:
        abandoned = self._abandoned
        if abandoned is not None and abandoned.took_over(status):
            # the board took over a selection whose wait was given up: ours after all
            self._expected_crc, self._abandoned = abandoned.crc, None
        expected = self._expected_crc
        selecting = self._selecting
        if expected is None or status.selection_crc == expected or (
                selecting is not None and selecting.took_over(status)):
            self._table_mismatch = None
            return
        previous = self._table_mismatch
        mismatch = TableMismatch(expected, status.selection_crc, status.selection)
        self._table_mismatch = mismatch
        if previous is not None and previous.reported == mismatch.reported:
            return  # already reported: the same wrong selection still runs
        self._counters.add("table_mismatches")
        log.warning("board runs a selection the host did not activate", extra={
            "node_id": self.node_id, "expected_crc": f"{expected:#010x}",
            "reported_crc": f"{status.selection_crc:#010x}",
            "selection": str(status.selection)})
        self._fail_pending(mismatch, spare_rest_commands=True)
        self._terminate_telemetry(mismatch)
