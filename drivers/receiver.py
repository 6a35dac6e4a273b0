"""Receive side of the client: the board's frames, handed over by the notifier thread and
decoded on the event loop.

Threading: python-can's notifier thread calls :meth:`FrameReceiver.on_frame`, which only
appends to a deque and schedules one drain on the loop. The drain decodes in bus order,
assembles heartbeats (STATUS_POSITION + STATUS_MOTION + BANK_STATUS x 3 +
SELECTION_STATUS, completed by STATUS -> :class:`BoardStatus`),
detects board restarts, unwraps telemetry, keeps the receive counters and hands the
results to the client's callbacks, on the loop and in bus order. Malformed and unknown
frames are counted, never raised.
"""

from __future__ import annotations

import asyncio
import collections
import contextlib
import threading
import time
from collections.abc import Callable
from typing import Any

import can

from piezo_ilc.drivers.board_status import (
    BankStatus,
    BoardStatus,
    Counters,
    QueueStatus,
    SelectionStatus,
)
from piezo_ilc.drivers.errors import ProtocolError
from piezo_ilc.drivers.motion_feed import BoardClock
from piezo_ilc.drivers.protocol import codec
from piezo_ilc.drivers.protocol import telemetry as telemetry_codec
from piezo_ilc.drivers.protocol.constants import (
    ALPHA_SCALE_RAD,
    BANK_STATUS_ID,
    COMMAND_ACK_ID,
    QUEUE_STATUS_ID,
    SAMPLE_RATE_HZ,
    SELECTION_STATUS_ID,
    STATUS_ID,
    STATUS_MOTION_ID,
    STATUS_POSITION_ID,
    TABLE_BANKS,
    TELEMETRY_FD_ID,
    TELEMETRY_ID,
    UPLOAD_RESULT_ID,
    FaultFlag,
    split_id,
)
from piezo_ilc.drivers.stream import TelemetryBatch, TelemetryUnwrapper
from piezo_ilc.drivers.timeouts import RESET_DETECTION_S

_HEARTBEAT_IDS = frozenset(
    {STATUS_POSITION_ID, STATUS_MOTION_ID, BANK_STATUS_ID, SELECTION_STATUS_ID,
     QUEUE_STATUS_ID, STATUS_ID})
_TELEMETRY_IDS = frozenset({TELEMETRY_ID, TELEMETRY_FD_ID})
# what one heartbeat consists of besides STATUS (bank frames counted per bank)
_HEARTBEAT_PARTS: frozenset[object] = frozenset(
    {STATUS_POSITION_ID, STATUS_MOTION_ID, SELECTION_STATUS_ID}
    | {("bank", bank) for bank in range(TABLE_BANKS)})


def call_in_loop(loop: asyncio.AbstractEventLoop | None, callback: Any, *args: Any) -> None:
    """Schedule ``callback(*args)`` on ``loop`` from another thread (dropped once it closed)."""
    if loop is None or loop.is_closed():
        return
    with contextlib.suppress(RuntimeError):  # loop closed between check and call
        loop.call_soon_threadsafe(callback, *args)


class FrameReceiver:
    """Decodes one board's frames for :class:`drivers.client.BoardClient`."""

    def __init__(self, counters: Counters, *, fd: bool,
                 on_status: Callable[[BoardStatus, bool], None],
                 on_telemetry: Callable[[TelemetryBatch], None],
                 on_ack: Callable[[codec.CommandAck], None],
                 on_upload_result: Callable[[codec.UploadResultFrame, int], None]) -> None:
        """``on_status(status, restarted)``: a complete heartbeat; ``restarted``: the board
        restarted since the previous one (its clock went back, or POWER_ON reappeared);
        ``on_upload_result(verdict, arrived_ns)``: host monotonic ns it arrived (notifier
        thread, in bus order with the ISO-TP stack's flow controls)."""
        self._on_status_cb = on_status
        self._on_telemetry_cb = on_telemetry
        self._on_ack_cb = on_ack
        self._on_upload_result_cb = on_upload_result
        self._counters = counters
        self._unwrapper = TelemetryUnwrapper(fd=fd)
        self._inbox: collections.deque[can.Message] = collections.deque()
        self._verdict_arrivals: collections.deque[int] = collections.deque()
        self._drain_scheduled = False
        self._wake_lock = threading.Lock()
        self._loop: asyncio.AbstractEventLoop | None = None
        self._closed = False
        self._motion: codec.StatusMotionFrame | None = None
        self._position: codec.StatusPositionFrame | None = None
        self._banks: list[BankStatus | None] = [None] * TABLE_BANKS
        self._selection: codec.SelectionStatusFrame | None = None
        self._queue: codec.QueueStatusFrame | None = None
        self.clock = BoardClock()
        """The board's sample clock as this host sees it (from telemetry arrivals)."""
        self._telemetry_arrived = 0.0  # host monotonic time of the latest telemetry frame
        # parts of the heartbeat in progress received since the previous STATUS
        self._fresh: set[object] = set()
        self.status: BoardStatus | None = None
        """Latest complete heartbeat, None before the first one."""
        self.fresh_banks: frozenset[int] = frozenset()
        """Banks whose BANK_STATUS arrived with the latest heartbeat."""

    def start(self, loop: asyncio.AbstractEventLoop) -> None:
        """Frames from now on are decoded on ``loop``."""
        self._loop = loop

    def close(self) -> None:
        """Frames from now on (and those not yet drained) are dropped."""
        self._closed = True

    # ------------------------------------------------ thread side (notifier)
    def on_frame(self, msg: can.Message) -> None:
        base = split_id(msg.arbitration_id)[0]
        if base in _TELEMETRY_IDS:
            self._telemetry_arrived = time.monotonic()  # stamped here, not when drained
        elif base == UPLOAD_RESULT_ID:
            self._verdict_arrivals.append(time.monotonic_ns())
        self._inbox.append(msg)
        with self._wake_lock:
            if self._drain_scheduled:
                return
            self._drain_scheduled = True
        call_in_loop(self._loop, self._drain)

    # ------------------------------------------------ loop side
    def _drain(self) -> None:
        with self._wake_lock:
            self._drain_scheduled = False
        if self._closed:
            self._inbox.clear()
            self._verdict_arrivals.clear()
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
                elif base in _HEARTBEAT_IDS and (classic or fd):
                    # keep bus order: telemetry received before a heartbeat is unwrapped
                    # before that heartbeat may re-anchor the stream
                    self._inbox.appendleft(msg)
                    self._flush_telemetry(classic, fd)
                    classic, fd = [], []
                elif base == STATUS_POSITION_ID:
                    self._position = codec.decode_status_position(msg.data)
                    self._fresh.add(STATUS_POSITION_ID)
                elif base == STATUS_MOTION_ID:
                    self._motion = codec.decode_status_motion(msg.data)
                    self._fresh.add(STATUS_MOTION_ID)
                elif base == BANK_STATUS_ID:
                    bank = codec.decode_bank_status(msg.data)
                    self._banks[bank.bank] = BankStatus(bank.bank, bank.valid, bank.table_length,
                                                        bank.knot_code, bank.crc32)
                    self._fresh.add(("bank", bank.bank))
                elif base == SELECTION_STATUS_ID:
                    self._selection = codec.decode_selection_status(msg.data)
                    self._fresh.add(SELECTION_STATUS_ID)
                elif base == QUEUE_STATUS_ID:
                    self._queue = codec.decode_queue_status(msg.data)
                    self._fresh.add(QUEUE_STATUS_ID)
                elif base == STATUS_ID:
                    self._on_status(codec.decode_status(msg.data))
                elif base == COMMAND_ACK_ID:
                    self._on_ack_cb(codec.decode_command_ack(msg.data))
                elif base == UPLOAD_RESULT_ID:
                    arrived_ns = self._verdict_arrivals.popleft()
                    self._on_upload_result_cb(codec.decode_upload_result(msg.data), arrived_ns)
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
        if len(batch):
            self.clock.note(int(batch.seq[-1]), self._telemetry_arrived)
        self._counters.add("samples_received", len(batch))
        self._counters.add("samples_lost", batch.lost)
        self._on_telemetry_cb(batch)

    def _on_status(self, frame: codec.StatusFrame) -> None:
        motion, position, selection = self._motion, self._position, self._selection
        fresh, self._fresh = self._fresh, set()
        banks = tuple(self._banks)
        if motion is None or position is None or selection is None or None in banks:
            return  # the first heartbeat is complete only once its parts have arrived
        if not fresh >= _HEARTBEAT_PARTS:
            self._counters.add("incomplete_heartbeats")  # a part lost: its last report stays
        self.fresh_banks = frozenset(b for b in range(TABLE_BANKS) if ("bank", b) in fresh)
        # like every part, a QUEUE_STATUS lost from one heartbeat keeps its last report;
        # None only while none ever came (a version-2 board sends none)
        queue_frame = self._queue
        queue = None if queue_frame is None else QueueStatus(
            queue_frame.protocol_version, queue_frame.queue_depth, queue_frame.hold_mode,
            queue_frame.last_refusal, queue_frame.queue_lead_s, queue_frame.segments_accepted,
            queue_frame.segments_refused, queue_frame.underruns, queue_frame.host_timeouts)
        status = BoardStatus(
            state=frame.state, fault_flags=frame.fault_flags, selection=frame.selection,
            selection_crc=frame.selection_crc, selection_pending=frame.selection_pending,
            banks=tuple(b for b in banks if b is not None),
            selection_status=SelectionStatus(
                selection.pending, selection.selection, selection.token,
                selection.alpha_raw * ALPHA_SCALE_RAD, selection.switch_count),
            alpha_rad=motion.alpha_rad, step_frequency_hz=motion.step_frequency_hz,
            position_counts=position.position_counts, time=position.board_time_s,
            malformed_frames=frame.malformed_frames, queue=queue,
        )
        previous = self.status
        self.status = status
        self._counters.add("status_frames")
        restarted = previous is not None and (
            status.time < previous.time - RESET_DETECTION_S
            or (FaultFlag.POWER_ON in status.fault_flags
                and FaultFlag.POWER_ON not in previous.fault_flags)
        )
        if restarted:
            self._counters.add("board_resets")
            self._unwrapper.reset()
            self.clock.reset()
        if not self.clock.known:  # no telemetry yet: the heartbeat's board time (ms)
            self.clock.note(round(status.time * SAMPLE_RATE_HZ), time.monotonic())
        self._unwrapper.note_status(status.time, status.alpha_rad, status.position_counts)
        self._on_status_cb(status, restarted)
