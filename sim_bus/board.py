"""Simulated amplifier board on any python-can bus: the board's side of the protocol.

Runs in its own thread, paced to real time in ticks of ``tick_s`` (default 10 ms = 100
samples at 10 kHz). Each tick: apply received commands, selections, motion segments and
holds, enforce the host liveness timeout and stop a queue that runs dry (both controlled
stops at the configured deceleration), take f_alpha per sample from the motion queue
(``drivers.protocol.motion``) plus the position hold's correction on the encoder,
integrate alpha, output the running selection's blend of two
banks at alpha (a pending selection takes over, on all channels, at the first sample at or
beyond its switch angle), clamp to the voltage range, step the plant, stream telemetry,
and heartbeat at 20 Hz. Uploads arrive over ISO-TP into one of three banks and are verified
(header, length, CRC32) before they are stored; a transfer cut off is answered INCOMPLETE.

Uses only ``drivers.protocol`` from the driver package (never the host client).
"""

from __future__ import annotations

import collections
import contextlib
import math
import queue
import threading
import time
import zlib
from collections.abc import Callable
from dataclasses import dataclass
from typing import Any

import can
import isotp
import numpy as np
import numpy.typing as npt

from piezo_ilc.drivers.protocol import codec, telemetry
from piezo_ilc.drivers.protocol.constants import (
    ALPHA_SCALE_RAD,
    BANK_STATUS_ID,
    COMMAND_ACK_ID,
    COMMAND_ID,
    DAC_CODE_MAX,
    DEFAULT_DECELERATION_HZ_PER_S,
    DEFAULT_HOST_TIMEOUT_S,
    HEARTBEAT_RATE_HZ,
    HOLD_ID,
    HOST_ALIVE_ID,
    MOTION_CONFIG_ID,
    PROTOCOL_VERSION,
    QUEUE_STATUS_ID,
    RETIRED_SETPOINT_ID,
    SAMPLE_RATE_HZ,
    SEGMENT_ID,
    SELECT_ID,
    SELECTION_STATUS_ID,
    STATUS_ID,
    STATUS_MOTION_ID,
    STATUS_POSITION_ID,
    TABLE_BANKS,
    TELEMETRY_CLASSIC_DECIMATION,
    TELEMETRY_FD_ID,
    TELEMETRY_ID,
    TRANSFER_HEADER_MAX_SIZE,
    UPLOAD_BANK_UNKNOWN,
    UPLOAD_RESULT_ID,
    BoardState,
    Command,
    CommandResult,
    FaultFlag,
    HoldMode,
    SegmentRefusal,
    UploadStatus,
    frame_id,
    isotp_ids,
    split_id,
)
from piezo_ilc.drivers.protocol.errors import ProtocolError
from piezo_ilc.drivers.protocol.isotp_stack import ISOTP_TIMEOUT_S, FilteredNotifierStack
from piezo_ilc.drivers.protocol.motion import MotionPlan, unwrap_start
from piezo_ilc.drivers.protocol.selection import (
    BankContent,
    blend_output,
    check_selection,
    high_weight,
    next_cycle_boundary,
    selection_crc,
    switch_index,
)
from piezo_ilc.drivers.protocol.tables import (
    HEADER_SIZE,
    TransferRejected,
    decode_transfer,
    peek_header,
)
from piezo_ilc.sim_bus.board_plant import physics_plant_factory

TWO_PI = 2.0 * math.pi
DEFAULT_VOLTAGE_RANGE = (-250.0, 250.0)
# A tick later than this is not caught up sample by sample: the board skips ahead (and
# counts an overrun) rather than bursting seconds of telemetry at once.
MAX_LAG_S = 0.5
# Records of selections and stops the board keeps for tests (bounded: a long soak).
RECORDS_KEPT = 100_000
# How long stop() waits for the board thread before giving up on it.
STOP_JOIN_TIMEOUT_S = 5.0
# Odd 64-bit constants of SplitMix64 (Steele, Lea, Flood 2014), the mixer of dither_offsets.
_SPLITMIX_GAMMA = np.uint64(0x9E3779B97F4A7C15)
_SPLITMIX_M1 = np.uint64(0xBF58476D1CE4E5B9)
_SPLITMIX_M2 = np.uint64(0x94D049BB133111EB)


def dither_offsets(blocks: npt.NDArray[np.int64], seed: int) -> npt.NDArray[np.int64]:
    """Offset 0..TELEMETRY_CLASSIC_DECIMATION-1 of the sample classic telemetry sends from
    each block of board samples (block b = indices 10b .. 10b+9).

    A hash of (block, seed), not a stateful generator: the choice for a block does not
    depend on how ticks, overruns or a reset cut the sample stream, so the same block
    always yields the same sample. The host never needs it: each frame carries the index.
    """
    with np.errstate(over="ignore"):  # the mixer works modulo 2^64 on purpose
        # the (block + 1)-th SplitMix64 state from the seed, then its output mixer
        z = (blocks.astype(np.uint64) + np.uint64(1)) * _SPLITMIX_GAMMA
        z += np.uint64(seed % (1 << 64))
        z = (z ^ (z >> np.uint64(30))) * _SPLITMIX_M1
        z = (z ^ (z >> np.uint64(27))) * _SPLITMIX_M2
        z ^= z >> np.uint64(31)
    offsets: npt.NDArray[np.int64] = (z % np.uint64(TELEMETRY_CLASSIC_DECIMATION)).astype(
        np.int64)
    return offsets


@dataclass(frozen=True)
class StoredBank:
    """A verified table in one bank: volts (4, L) and what the heartbeat reports of it."""

    volts: npt.NDArray[np.float64]
    content: BankContent

    @property
    def table_length(self) -> int:
        return int(self.volts.shape[1])


@dataclass(frozen=True)
class PendingSelection:
    """A selection waiting for its switch angle (α units of 2π/2^16)."""

    banks: tuple[int, int]
    token: int
    switch_alpha_raw: int


# Host -> board frames this board takes (the retired SETPOINT is counted malformed).
_HOST_FRAMES = frozenset({COMMAND_ID, SELECT_ID, SEGMENT_ID, HOLD_ID, MOTION_CONFIG_ID,
                          HOST_ALIVE_ID, RETIRED_SETPOINT_ID})

# ISO-TP reception errors after which the board has lost the transfer in progress: it
# answers INCOMPLETE (a reception interrupted by a new first frame gets no answer: the new
# transfer's verdict would be taken for it).
_CUT_OFF_ERRORS = (isotp.errors.ConsecutiveFrameTimeoutError, isotp.errors.WrongSequenceNumberError)


class BoardIsoTpStack(FilteredNotifierStack):
    """The board's ISO-TP stack; remembers the header of the transfer being received, so a
    transfer cut off is answered with the bank and length it claimed."""

    def __init__(self, *args: Any, **kwargs: Any) -> None:
        super().__init__(*args, **kwargs)
        self._header = bytearray()
        self.first_frames_to_ignore = 0  # fault injection: a peer too slow to answer

    def received_header(self) -> bytes:
        """The first bytes of the payload of the current (or last) reception."""
        return bytes(self._header[:TRANSFER_HEADER_MAX_SIZE])

    def _on_message_received(self, msg: can.Message) -> None:
        if msg.arbitration_id == self._rxid and not msg.is_extended_id and msg.data:
            data = bytes(msg.data)
            kind = data[0] >> 4
            if kind == 1 and self.first_frames_to_ignore > 0:
                self.first_frames_to_ignore -= 1  # no flow control: the sender times out
                return
            if kind == 1 and len(data) >= 2:  # first frame: 12-bit length, 0 = 32-bit escape
                escaped = (data[0] & 0x0F) == 0 and data[1] == 0
                self._header = bytearray(data[6 if escaped else 2:])
            elif kind == 2 and len(self._header) < TRANSFER_HEADER_MAX_SIZE:
                self._header += data[1:]
        super()._on_message_received(msg)


class SimulatedBoard:
    """One simulated board (node id 0..15) on a python-can bus or a transport's bus."""

    def __init__(self, bus_or_transport: Any, node_id: int, plant: Any = None, *,
                 seed: int = 0, fd: bool = False, watchdog_s: float = DEFAULT_HOST_TIMEOUT_S,
                 deceleration_hz_per_s: float = DEFAULT_DECELERATION_HZ_PER_S,
                 tick_s: float = 0.01, keep_truth: bool = False,
                 isotp_timeout_s: float = ISOTP_TIMEOUT_S,
                 real_time_factor: float = 1.0) -> None:
        """``real_time_factor``: board seconds per wall-clock second (below 1: a board
        whose clock runs slow, telemetry and periodic heartbeats included, e.g. in an
        unaccelerated VM whose host cannot take them at the full rate; ISO-TP timing and
        the heartbeats that report an event at once stay on the wall clock)."""
        frame_id(0, node_id)
        if not (watchdog_s >= 0 and deceleration_hz_per_s >= 0 and 0.001 <= tick_s <= 0.05):
            raise ValueError("watchdog_s and deceleration must be >= 0 and tick_s within "
                             "1..50 ms")
        if not 0.0 < real_time_factor <= 1.0 or round(
                tick_s * SAMPLE_RATE_HZ * real_time_factor) < 1:
            raise ValueError("real_time_factor must be within (0, 1] and leave a tick at "
                             "least one sample")
        if hasattr(bus_or_transport, "notifier") and hasattr(bus_or_transport, "bus"):
            self.bus: can.BusABC = bus_or_transport.bus
            self._notifier: can.Notifier = bus_or_transport.notifier
            self._owns_notifier = False
        elif isinstance(bus_or_transport, can.BusABC):
            self.bus = bus_or_transport
            self._notifier = can.Notifier(self.bus, [], timeout=0.05)
            self._owns_notifier = True
        else:
            raise TypeError("bus_or_transport must be a can.BusABC or a transport")
        self.node_id = node_id
        self.fd = fd
        self.seed = seed
        # power-up motion configuration (MOTION_CONFIG changes it until the next reset)
        self.default_watchdog_s = watchdog_s
        self.default_deceleration_hz_per_s = deceleration_hz_per_s
        self.tick_s = tick_s
        self.keep_truth = keep_truth
        self.isotp_timeout_s = isotp_timeout_s
        self.samples_per_tick = round(tick_s * SAMPLE_RATE_HZ * real_time_factor)
        self.real_time_factor = real_time_factor
        # plant: a factory seed -> plant, actuator params, or None (default actuator)
        if callable(plant) and not hasattr(plant, "voltage_max"):
            self._plant_factory: Callable[[int], Any] = plant
            self.voltage_range = DEFAULT_VOLTAGE_RANGE
        else:
            self._plant_factory = physics_plant_factory(plant)
            self.voltage_range = (
                (float(plant.voltage_min), float(plant.voltage_max))
                if plant is not None else DEFAULT_VOLTAGE_RANGE
            )
        # fault injection (tests, demos)
        self.telemetry_drop_fraction = 0.0
        self.silent = False
        self.reject_uploads: UploadStatus | None = None
        self.error: Exception | None = None  # what stopped the board thread, if anything
        # counters
        self.malformed_frames = 0
        self.frames_sent = 0
        self.telemetry_frames_dropped = 0
        self.telemetry_samples_dropped = 0
        self.watchdog_trips = 0  # host liveness timeouts (controlled stops)
        self.last_watchdog_delay_s: float | None = None  # host silence when it tripped
        self.underruns = 0
        self.segments_accepted = 0
        self.segments_refused = 0
        self.last_refusal = SegmentRefusal.NONE
        # (board sample index, cause) of every controlled stop: "underrun", "host timeout"
        self.controlled_stops: collections.deque[tuple[int, str]] = collections.deque(
            maxlen=RECORDS_KEPT)
        # (selection, alpha of its first sample, token) of every selection that took over,
        # and (first sample index, selection CRC) of each: the truth tests hold the host's
        # records against; the newest RECORDS_KEPT (a board that runs for months)
        self.bank_switches: collections.deque[tuple[tuple[int, int], float, int]] = (
            collections.deque(maxlen=RECORDS_KEPT))
        self.selection_log: collections.deque[tuple[int, int]] = collections.deque(
            maxlen=RECORDS_KEPT)
        # (board sample index, bank, CRC) of every upload the board accepted
        self.upload_log: collections.deque[tuple[int, int, int]] = collections.deque(
            maxlen=RECORDS_KEPT)
        self.send_errors = 0
        self.overruns = 0
        self.uploads_accepted = 0
        self.uploads_rejected = 0
        self.uploads_cut_off = 0
        self._inbox: queue.SimpleQueue[can.Message] = queue.SimpleQueue()
        # headers of transfers the ISO-TP thread saw cut off, answered by the tick thread
        self._send_lock = threading.Lock()
        self._rng = np.random.default_rng(seed)
        self._stop = threading.Event()
        self._thread: threading.Thread | None = None
        self._reset_requested = threading.Event()
        self._listener_added = False
        self._isotp: BoardIsoTpStack | None = None
        self.truth: list[tuple[npt.NDArray[np.int64], npt.NDArray[np.int64],
                               npt.NDArray[np.int64]]] = []
        self._power_on()

    # ------------------------------------------------------------------ lifecycle
    def start(self) -> None:
        """Start the board thread (real-time paced)."""
        if self._thread is not None:
            raise RuntimeError("board already started")
        self._notifier.add_listener(self._on_message)
        self._listener_added = True
        self._start_isotp()
        self._thread = threading.Thread(target=self._run, name=f"sim-board-{self.node_id}",
                                        daemon=True)
        self._thread.start()

    def stop(self) -> None:
        """Stop the thread, the ISO-TP stack and an owned notifier (idempotent)."""
        self._stop.set()
        if self._thread is not None and self._thread is not threading.current_thread():
            self._thread.join(STOP_JOIN_TIMEOUT_S)
        self._stop_isotp()
        if self._listener_added:
            self._listener_added = False
            with contextlib.suppress(ValueError):
                self._notifier.remove_listener(self._on_message)
        if self._owns_notifier:
            self._notifier.stop(timeout=2.0)
            self._owns_notifier = False

    def __enter__(self) -> SimulatedBoard:
        self.start()
        return self

    def __exit__(self, *exc_info: object) -> None:
        self.stop()

    def reset(self) -> None:
        """Power cycle: tables, state, alpha, clock and any transfer in progress are lost."""
        if self._thread is None:
            self._power_on()
        else:
            self._reset_requested.set()

    # ------------------------------------------------------------------ state
    def _power_on(self) -> None:
        self.state = BoardState.IDLE
        self.fault_flags = FaultFlag.POWER_ON
        self.banks: list[StoredBank | None] = [None] * TABLE_BANKS
        self.selection: tuple[int, int] | None = None  # running (low, high)
        self.selection_token = 0
        self.selection_alpha_raw = 0  # where the running selection took over
        self.pending: PendingSelection | None = None
        self.switch_count = 0
        self.alpha_rad = 0.0
        self.step_frequency_hz = 0.0
        self.sample_index = 0
        self.zero_offset = 0
        self.position_counts = 0
        self._raw_counts = 0
        self.plan = MotionPlan()
        self.hold: codec.HoldFrame | None = None
        self.watchdog_s = self.default_watchdog_s
        self.deceleration_hz_per_s = self.default_deceleration_hz_per_s
        self._last_host_tick = 0  # board sample index of the last host frame to this node
        self._status_counter = 0
        self._plant = self._plant_factory(self.seed)

    @property
    def enabled(self) -> bool:
        return self.state in (BoardState.READY, BoardState.WALKING)

    @property
    def walking(self) -> bool:
        return self.state is BoardState.WALKING and self.step_frequency_hz != 0.0

    @property
    def table_crcs(self) -> list[int]:
        """Data CRC32 of each bank (0 when empty)."""
        return [0 if bank is None else bank.content.crc32 for bank in self.banks]

    @property
    def active_bank(self) -> int:
        """Low bank of the running selection (0 without one): the bank a one-bank
        selection runs."""
        return 0 if self.selection is None else self.selection[0]

    def contents(self) -> tuple[BankContent | None, ...]:
        return tuple(None if bank is None else bank.content for bank in self.banks)

    def running_crc(self) -> int:
        """STATUS.selection_crc: what identifies the running selection (0 without one)."""
        if self.selection is None:
            return 0
        low, high = (self.banks[b] for b in self.selection)
        assert low is not None and high is not None  # banks in a selection stay valid
        return selection_crc(low.content, high.content)

    @property
    def board_time_s(self) -> float:
        return self.sample_index / SAMPLE_RATE_HZ

    # ------------------------------------------------------------------ I/O
    def _on_message(self, msg: can.Message) -> None:
        # notifier thread: keep only this node's host frames; the tick thread does the work
        if self.silent or msg.is_error_frame or msg.is_extended_id:
            return
        base, node = split_id(msg.arbitration_id)
        if node == self.node_id and base in _HOST_FRAMES:
            self._inbox.put(msg)

    def _send(self, base: int, data: bytes, *, fd: bool = False) -> None:
        if self.silent:
            return
        self._send_raw(can.Message(arbitration_id=frame_id(base, self.node_id), data=data,
                                   is_extended_id=False, is_fd=fd, bitrate_switch=fd))

    def _send_raw(self, msg: can.Message) -> None:
        try:
            with self._send_lock:
                self.bus.send(msg)
            self.frames_sent += 1
        except (can.CanError, OSError, ValueError):
            self.send_errors += 1  # a full queue or a bus error: the frame is lost

    def _start_isotp(self) -> None:
        def send(msg: can.Message) -> None:
            if not self.silent:
                self._send_raw(msg)

        host_to_board, board_to_host = isotp_ids(fd=self.fd)
        stack = BoardIsoTpStack(
            self.bus, self._notifier, txid=frame_id(board_to_host, self.node_id),
            rxid=frame_id(host_to_board, self.node_id), fd=self.fd, send=send,
            error_handler=self._on_isotp_error, timeout_s=self.isotp_timeout_s,
        )
        stack.start()
        self._isotp = stack

    def _on_isotp_error(self, error: Exception) -> None:
        # ISO-TP thread: a transfer was cut off. Answered INCOMPLETE here, at once, before
        # the stack takes the next first frame: the host counts an answer as its transfer's
        # only after that transfer's flow control (PROTOCOL.md, "Table transfer")
        stack = self._isotp
        if not isinstance(error, _CUT_OFF_ERRORS) or stack is None:
            return
        header = peek_header(stack.received_header())
        bank, length = header if header is not None else (UPLOAD_BANK_UNKNOWN, 0)
        self.uploads_cut_off += 1
        self._send(UPLOAD_RESULT_ID, codec.encode_upload_result(codec.UploadResultFrame(
            UploadStatus.INCOMPLETE, bank if 0 <= bank < TABLE_BANKS else UPLOAD_BANK_UNKNOWN,
            length, 0)))

    def _stop_isotp(self) -> None:
        if self._isotp is not None:
            self._isotp.stop()
            self._isotp = None

    # ------------------------------------------------------------------ thread
    def _run(self) -> None:
        next_tick = time.monotonic()
        next_heartbeat = next_tick
        # heartbeat by the wall clock: a board that cannot keep real time still says so
        heartbeat_period = 1.0 / (HEARTBEAT_RATE_HZ * self.real_time_factor)
        while not self._stop.is_set():
            now = time.monotonic()
            if now < next_tick:
                self._stop.wait(next_tick - now)
                continue
            if now - next_tick > MAX_LAG_S:
                self.overruns += 1
                next_tick = now
            if self._reset_requested.is_set():
                self._reset_requested.clear()
                self._stop_isotp()
                self._power_on()
                while not self._inbox.empty():
                    self._inbox.get_nowait()
                self._start_isotp()
            try:
                self._handle_inbox()
                self._handle_uploads()
                self._advance()
            except Exception as exc:
                # a real board that crashes stops talking; the host sees BoardLost
                self.error = exc
                self.silent = True
                return
            if now >= next_heartbeat:
                self._heartbeat()
                next_heartbeat = max(next_heartbeat + heartbeat_period, now)
            next_tick += self.tick_s

    def _handle_inbox(self) -> None:
        while not self._inbox.empty():
            msg = self._inbox.get_nowait()
            base, _ = split_id(msg.arbitration_id)
            self._last_host_tick = self.sample_index  # any host frame shows the host alive
            try:
                if base == SEGMENT_ID:
                    self._on_segment(codec.decode_segment(msg.data))
                elif base == HOLD_ID:
                    self._on_hold(codec.decode_hold(msg.data))
                elif base == MOTION_CONFIG_ID:
                    config = codec.decode_motion_config(msg.data)
                    self.deceleration_hz_per_s = config.deceleration_hz_per_s
                    self.watchdog_s = config.host_timeout_s
                elif base == HOST_ALIVE_ID:
                    codec.decode_host_alive(msg.data)
                elif base == SELECT_ID:
                    self._on_select(codec.decode_select(msg.data))
                elif base == COMMAND_ID:
                    self._on_command(codec.decode_command(msg.data))
                else:  # the retired SETPOINT of protocol version 2
                    raise ProtocolError(f"retired frame id {msg.arbitration_id:#x}")
            except ProtocolError:
                self.malformed_frames += 1
                self.fault_flags |= FaultFlag.MALFORMED_FRAME

    def _on_segment(self, frame: codec.SegmentFrame) -> None:
        if not self.enabled:
            refusal = SegmentRefusal.NOT_ENABLED
        else:
            start = unwrap_start(frame.start_tick, self.sample_index)
            refusal = self.plan.insert(start, frame.duration_ticks, frame.end_hz,
                                       self.sample_index)
        if refusal is SegmentRefusal.NONE:
            self.segments_accepted += 1
        else:
            self.segments_refused += 1
            self.last_refusal = refusal
            self.fault_flags |= FaultFlag.SEGMENT_REFUSED

    def _on_hold(self, frame: codec.HoldFrame) -> None:
        self.hold = None if frame.mode is HoldMode.OFF or not self.enabled else frame

    def _controlled_stop(self, tick: int, cause: str, flag: FaultFlag) -> None:
        """Ramp f_alpha to 0 from ``tick`` at the configured deceleration; latch ``flag``."""
        self.plan.stop_at(tick, self.deceleration_hz_per_s)
        self.hold = None
        self.fault_flags |= flag
        self.controlled_stops.append((tick, cause))

    def _moving(self) -> bool:
        return bool(len(self.plan)) or self.step_frequency_hz != 0.0 or self.hold is not None

    def _supervise_motion(self, n: int) -> None:
        """Host liveness and queue underrun, checked once per tick before it runs."""
        now = self.sample_index
        silent_s = (now - self._last_host_tick) / SAMPLE_RATE_HZ
        if self.watchdog_s > 0.0 and silent_s > self.watchdog_s and self._moving():
            self.watchdog_trips += 1
            self.last_watchdog_delay_s = silent_s
            self._controlled_stop(now, "host timeout", FaultFlag.WATCHDOG)
            self._last_host_tick = now  # one trip per silence: the stop is under way
        end = self.plan.end_tick
        if end is not None and end < now + n and self.plan.end_hz != 0.0:
            self.underruns += 1
            self._controlled_stop(max(end, now), "underrun", FaultFlag.UNDERRUN)

    def _correction_hz(self) -> float:
        """The position hold's f_alpha correction for this tick (0 without a hold)."""
        hold = self.hold
        if hold is None:
            return 0.0
        remaining = self.plan.remaining_cycles(self.sample_index)
        if hold.mode is HoldMode.AT_END and len(self.plan):
            return 0.0  # AT_END: only once the queue has ended
        reference = hold.target_counts - hold.counts_per_cycle * remaining
        error = reference - self.position_counts
        correction = hold.gain_per_s * error / hold.counts_per_cycle  # Hz = cycles/s
        limit = hold.max_correction_hz
        return max(-limit, min(limit, correction))

    def _on_command(self, frame: codec.CommandFrame) -> None:
        result = CommandResult.OK
        command = frame.command
        if command is Command.ENABLE:
            if self.state is BoardState.FAULT:
                result = CommandResult.FAULT_ACTIVE
            elif self.selection is None:
                result = CommandResult.NO_TABLE  # never enable without a verified selection
            elif not self.enabled:
                self.state = BoardState.READY
        elif command is Command.DISABLE:
            self._halt_now()
            if self.state is not BoardState.FAULT:
                self.state = BoardState.IDLE
        elif command is Command.STOP:
            # a controlled stop: the queue is replaced by a ramp to 0 at the deceleration
            self.plan.stop_at(self.sample_index, self.deceleration_hz_per_s)
            self.hold = None
        elif command is Command.ESTOP:
            self._halt_now()  # at once: outputs 0 V, ahead of everything queued
            self.state = BoardState.FAULT
            self.fault_flags |= FaultFlag.ESTOP
        elif command is Command.ZERO_POSITION:
            self.zero_offset = self._raw_counts
            self.position_counts = 0
            self.hold = None  # its target was in the old frame
        elif command is Command.CLEAR_FAULT:
            self.fault_flags = FaultFlag.NONE
            if self.state is BoardState.FAULT:
                self.state = BoardState.IDLE
        else:  # SELECT_BANKS has its own frame
            result = CommandResult.UNKNOWN_COMMAND
        self._ack(command, frame.token, result)
        if command is Command.ESTOP:
            self._heartbeat()  # the latch is reported at once, not at the next period

    def _halt_now(self) -> None:
        self.plan.clear()
        self.hold = None
        self.step_frequency_hz = 0.0

    def _ack(self, command: Command, token: int, result: CommandResult) -> None:
        self._send(COMMAND_ACK_ID, codec.encode_command_ack(
            codec.CommandAck(command, token, result, self.state)))

    def _on_select(self, frame: codec.SelectFrame) -> None:
        banks = (frame.low, frame.high)
        result = check_selection(frame.low, frame.high, self.contents())
        if result is CommandResult.OK:
            alpha_raw = round(self.alpha_rad / ALPHA_SCALE_RAD)
            if not self.walking:
                self._take_over(banks, frame.token, alpha_raw)
            else:
                direction = 1 if self.step_frequency_hz > 0 else -1
                target = frame.switch_alpha_raw
                if target is None:
                    target = next_cycle_boundary(alpha_raw, direction)
                self.pending = PendingSelection(banks, frame.token, target)
        self._ack(Command.SELECT_BANKS, frame.token, result)
        if result is CommandResult.OK:
            self._heartbeat()  # report the switch (or the pending one) without delay

    def _take_over(self, banks: tuple[int, int], token: int, alpha_raw: int,
                   offset: int = 0) -> None:
        self.selection, self.selection_token = banks, token
        self.selection_alpha_raw = alpha_raw
        self.pending = None
        self.switch_count += 1
        self.bank_switches.append((banks, alpha_raw * ALPHA_SCALE_RAD, token))
        # what ran from which sample on: the truth a test holds the host's records against
        self.selection_log.append((self.sample_index + offset, self.running_crc()))

    def _handle_uploads(self) -> None:
        stack = self._isotp
        while stack is not None and stack.available():
            payload = stack.recv()
            if payload is None:
                break
            verdict = self._store(bytes(payload))
            self._send(UPLOAD_RESULT_ID, codec.encode_upload_result(verdict))
            if verdict.status is UploadStatus.ACCEPTED:
                self._heartbeat()  # the host believes an upload once a heartbeat shows it

    def _store(self, payload: bytes) -> codec.UploadResultFrame:
        """Verify a received transfer and store it; the UPLOAD_RESULT to answer."""
        try:
            if self.reject_uploads is not None:
                header = peek_header(payload) or (0, 0)
                raise TransferRejected(
                    self.reject_uploads, "fault injection", bank=header[0] % TABLE_BANKS,
                    table_length=header[1], crc32=zlib.crc32(payload[HEADER_SIZE:]))
            transfer = decode_transfer(payload)
            claimed = {"bank": transfer.bank, "table_length": transfer.table_length,
                       "crc32": transfer.crc32}
            if self.pending is not None and transfer.bank in self.pending.banks:
                raise TransferRejected(UploadStatus.BUSY, "bank in the pending selection",
                                       **claimed)
            if self.selection is not None and transfer.bank in self.selection:
                raise TransferRejected(UploadStatus.BANK_ACTIVE, "bank in the running selection",
                                       **claimed)
        except TransferRejected as rejection:
            self.uploads_rejected += 1
            return codec.UploadResultFrame(rejection.status, rejection.bank,
                                           rejection.table_length, rejection.crc32)
        v_full = max(abs(v) for v in self.voltage_range)
        self.banks[transfer.bank] = StoredBank(
            transfer.codes.astype(np.float64) * (v_full / DAC_CODE_MAX),
            BankContent(transfer.crc32, transfer.knot_code))
        self.uploads_accepted += 1
        self.upload_log.append((self.sample_index, transfer.bank, transfer.crc32))
        return codec.UploadResultFrame(UploadStatus.ACCEPTED, transfer.bank,
                                       transfer.table_length, transfer.crc32)

    def _output(self, banks: tuple[int, int], alpha: npt.NDArray[np.float64]
                ) -> npt.NDArray[np.float64]:
        low, high = (self.banks[b] for b in banks)
        assert low is not None and high is not None  # banks in a selection stay valid
        weight = high_weight(self.step_frequency_hz, low.content, high.content)
        return blend_output(low.volts, high.volts, weight, alpha)

    def _advance(self) -> None:
        n = self.samples_per_tick
        dt = 1.0 / SAMPLE_RATE_HZ
        if self.enabled:
            self._supervise_motion(n)
            frequencies = self.plan.frequencies(self.sample_index, n) + self._correction_hz()
        else:
            frequencies = np.zeros(n)
        self.plan.drop_done(self.sample_index + n)
        # f in use over this tick: the blend weight, the direction of a pending switch
        self.step_frequency_hz = float(np.mean(frequencies))
        if self.enabled:
            self.state = BoardState.WALKING if np.any(frequencies != 0.0) else BoardState.READY
        alpha: npt.NDArray[np.float64] = self.alpha_rad + (TWO_PI * dt) * np.cumsum(frequencies)
        alpha_raw = np.rint(alpha / ALPHA_SCALE_RAD).astype(np.int64)
        switched = False
        pending = self.pending
        old: tuple[int, int] | None = None  # the selection before a switch in this tick
        first = 0  # first sample of the (new) running selection
        if pending is not None:
            # all four channels switch at the first sample at or beyond the switch angle in
            # the direction of motion; a board that stopped walking switches at once
            direction = (1 if self.step_frequency_hz > 0 else -1) if self.walking else 0
            index = switch_index(alpha_raw, pending.switch_alpha_raw, direction)
            if index is not None:
                old = self.selection
                self._take_over(pending.banks, pending.token, int(alpha_raw[index]), index)
                switched, first = True, index
        volts = np.zeros((4, n))
        if self.enabled:
            assert self.selection is not None  # enabled implies a running selection
            if old is not None and first > 0:
                volts[:, :first] = self._output(old, alpha[:first])
            volts[:, first:] = self._output(self.selection, alpha[first:])
            low, high = self.voltage_range
            if volts.min() < low or volts.max() > high:
                self.fault_flags |= FaultFlag.VOLTAGE_CLAMPED
                np.clip(volts, low, high, out=volts)
        chunk = self._plant.step(volts)
        raw_counts = np.asarray(chunk.encoder_counts, dtype=np.int64)
        counts = raw_counts - self.zero_offset
        seq = self.sample_index + np.arange(n, dtype=np.int64)
        self.alpha_rad = float(alpha[-1])
        self.step_frequency_hz = float(frequencies[-1])
        self.sample_index += n
        self._raw_counts = int(raw_counts[-1])
        self.position_counts = int(counts[-1])
        self._stream(seq, alpha_raw, counts)
        if switched:
            self._heartbeat()

    def _stream(self, seq: npt.NDArray[np.int64], alpha_raw: npt.NDArray[np.int64],
                counts: npt.NDArray[np.int64]) -> None:
        if self.fd:
            frames = telemetry.encode_fd(int(seq[0]), alpha_raw, counts)
            base = TELEMETRY_FD_ID
        else:
            # one sample per block of TELEMETRY_CLASSIC_DECIMATION, at the block's dithered
            # offset: a fixed offset would phase-lock to any f_alpha dividing 1 kHz
            block = TELEMETRY_CLASSIC_DECIMATION
            keep = seq % block == dither_offsets(seq // block, self.seed)
            seq, alpha_raw, counts = seq[keep], alpha_raw[keep], counts[keep]
            frames = telemetry.encode_classic(seq, alpha_raw, counts)
            base = TELEMETRY_ID
        if self.keep_truth:
            self.truth.append((seq, alpha_raw, counts))
        drop = self._rng.random(len(frames)) < self.telemetry_drop_fraction
        for data, dropped in zip(frames, drop, strict=True):
            if dropped:
                self.telemetry_frames_dropped += 1
                self.telemetry_samples_dropped += data[4] if self.fd else 1
            else:
                self._send(base, data, fd=self.fd)

    def _heartbeat(self) -> None:
        position = (self.position_counts + (1 << 31)) % (1 << 32) - (1 << 31)
        self._send(STATUS_POSITION_ID, codec.encode_status_position(
            codec.StatusPositionFrame(position, self.board_time_s)))
        self._send(STATUS_MOTION_ID, codec.encode_status_motion(
            codec.StatusMotionFrame(self.alpha_rad, self.step_frequency_hz)))
        for index, bank in enumerate(self.banks):
            frame = (codec.BankStatusFrame(index, False, 0, 0, 0) if bank is None else
                     codec.BankStatusFrame(index, True, bank.table_length,
                                           bank.content.knot_code, bank.content.crc32))
            self._send(BANK_STATUS_ID, codec.encode_bank_status(frame))
        pending = self.pending
        selection_frame = (
            codec.SelectionStatusFrame(True, pending.banks, pending.token,
                                       pending.switch_alpha_raw, self.switch_count)
            if pending is not None else
            codec.SelectionStatusFrame(False, self.selection, self.selection_token,
                                       self.selection_alpha_raw, self.switch_count))
        self._send(SELECTION_STATUS_ID, codec.encode_selection_status(selection_frame))
        end = self.plan.end_tick
        lead_s = 0.0 if end is None else max(0, end - self.sample_index) / SAMPLE_RATE_HZ
        self._send(QUEUE_STATUS_ID, codec.encode_queue_status(codec.QueueStatusFrame(
            PROTOCOL_VERSION, len(self.plan),
            HoldMode.OFF if self.hold is None else self.hold.mode, self.last_refusal, lead_s,
            self.segments_accepted, self.segments_refused, self.underruns,
            self.watchdog_trips)))
        self._send(STATUS_ID, codec.encode_status(codec.StatusFrame(
            state=self.state, selection=self.selection, selection_pending=pending is not None,
            fault_flags=self.fault_flags, selection_crc=self.running_crc(),
            status_counter=self._status_counter, malformed_frames=self.malformed_frames,
        )))
        self._status_counter = (self._status_counter + 1) & 0xFF

    def truth_arrays(self) -> tuple[npt.NDArray[np.int64], npt.NDArray[np.int64],
                                    npt.NDArray[np.int64]]:
        """Every telemetry sample the board produced (keep_truth=True): seq, alpha, counts."""
        if not self.truth:
            empty = np.zeros(0, dtype=np.int64)
            return empty, empty, empty
        seq, alpha, counts = zip(*list(self.truth), strict=True)
        return np.concatenate(seq), np.concatenate(alpha), np.concatenate(counts)
