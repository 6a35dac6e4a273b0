"""Simulated amplifier board on any python-can bus: the board's side of the protocol.

Runs in its own thread, paced to real time in ticks of ``tick_s`` (default 10 ms = 100
samples at 10 kHz). Each tick: apply received commands and set-points, enforce the
watchdog, integrate alpha from f_alpha, interpolate the ACTIVE bank at alpha (switching
banks only where alpha crosses a multiple of 2π), clamp to the voltage range, step the
plant, stream telemetry, and heartbeat at 20 Hz. Uploads arrive over ISO-TP and are
verified (header, length, CRC32) before they are stored.

Uses only ``drivers.protocol`` from the driver package (never the host client).
"""

from __future__ import annotations

import contextlib
import math
import queue
import threading
import time
from collections.abc import Callable
from typing import Any

import can
import numpy as np
import numpy.typing as npt

from piezo_ilc.drivers.protocol import codec, telemetry
from piezo_ilc.drivers.protocol.constants import (
    ALPHA_SCALE_RAD,
    COMMAND_ACK_ID,
    COMMAND_ID,
    HEARTBEAT_RATE_HZ,
    ISOTP_BOARD_TO_HOST_ID,
    ISOTP_HOST_TO_BOARD_ID,
    SAMPLE_RATE_HZ,
    SETPOINT_ID,
    STATUS_ID,
    STATUS_MOTION_ID,
    STATUS_POSITION_ID,
    TELEMETRY_CLASSIC_DECIMATION,
    TELEMETRY_FD_ID,
    TELEMETRY_ID,
    UPLOAD_RESULT_ID,
    BoardState,
    Command,
    CommandResult,
    FaultFlag,
    UploadStatus,
    frame_id,
    split_id,
)
from piezo_ilc.drivers.protocol.errors import ProtocolError
from piezo_ilc.drivers.protocol.isotp_stack import ISOTP_TIMEOUT_S, FilteredNotifierStack
from piezo_ilc.drivers.protocol.tables import (
    TransferRejected,
    decode_transfer,
    peek_bank,
    sample_tables,
)
from piezo_ilc.sim_bus.board_plant import physics_plant_factory

TWO_PI = 2.0 * math.pi
DEFAULT_VOLTAGE_RANGE = (-250.0, 250.0)
# A tick later than this is not caught up sample by sample: the board skips ahead (and
# counts an overrun) rather than bursting seconds of telemetry at once.
MAX_LAG_S = 0.5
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



class SimulatedBoard:
    """One simulated board (node id 0..15) on a python-can bus or a transport's bus."""

    def __init__(self, bus_or_transport: Any, node_id: int, plant: Any = None, *,
                 seed: int = 0, fd: bool = False, watchdog_s: float = 0.1,
                 tick_s: float = 0.01, keep_truth: bool = False,
                 isotp_timeout_s: float = ISOTP_TIMEOUT_S) -> None:
        frame_id(0, node_id)
        if not (watchdog_s > 0 and 0.001 <= tick_s <= 0.05):
            raise ValueError("watchdog_s must be > 0 and tick_s within 1..50 ms")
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
        self.watchdog_s = watchdog_s
        self.tick_s = tick_s
        self.keep_truth = keep_truth
        self.isotp_timeout_s = isotp_timeout_s
        self.samples_per_tick = round(tick_s * SAMPLE_RATE_HZ)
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
        self.watchdog_trips = 0
        self.last_watchdog_delay_s: float | None = None  # set-point age when it tripped
        self.bank_switches: list[tuple[int, float]] = []  # (bank, alpha where it took over)
        self.send_errors = 0
        self.overruns = 0
        self.setpoint_gaps = 0
        self.uploads_accepted = 0
        self.uploads_rejected = 0
        self._inbox: queue.SimpleQueue[can.Message] = queue.SimpleQueue()
        self._send_lock = threading.Lock()
        self._rng = np.random.default_rng(seed)
        self._stop = threading.Event()
        self._thread: threading.Thread | None = None
        self._reset_requested = threading.Event()
        self._listener_added = False
        self._isotp: FilteredNotifierStack | None = None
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
        self.tables: list[npt.NDArray[np.float64] | None] = [None, None]
        self.table_crcs = [0, 0]
        self.active_bank = 0
        self.pending_bank: int | None = None
        self.alpha_rad = 0.0
        self.step_frequency_hz = 0.0
        self.sample_index = 0
        self.zero_offset = 0
        self.position_counts = 0
        self._raw_counts = 0
        self._last_setpoint_sequence: int | None = None
        self._last_setpoint_at: float | None = None
        self._status_counter = 0
        self._plant = self._plant_factory(self.seed)

    @property
    def enabled(self) -> bool:
        return self.state in (BoardState.READY, BoardState.WALKING)

    @property
    def board_time_s(self) -> float:
        return self.sample_index / SAMPLE_RATE_HZ

    # ------------------------------------------------------------------ I/O
    def _on_message(self, msg: can.Message) -> None:
        # notifier thread: keep only this node's host frames; the tick thread does the work
        if self.silent or msg.is_error_frame or msg.is_extended_id:
            return
        base, node = split_id(msg.arbitration_id)
        if node == self.node_id and base in (COMMAND_ID, SETPOINT_ID):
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

        stack = FilteredNotifierStack(
            self.bus, self._notifier, txid=frame_id(ISOTP_BOARD_TO_HOST_ID, self.node_id),
            rxid=frame_id(ISOTP_HOST_TO_BOARD_ID, self.node_id), fd=self.fd, send=send,
            error_handler=lambda _error: None,  # a broken transfer simply never completes
            timeout_s=self.isotp_timeout_s,
        )
        stack.start()
        self._isotp = stack

    def _stop_isotp(self) -> None:
        if self._isotp is not None:
            self._isotp.stop()
            self._isotp = None

    # ------------------------------------------------------------------ thread
    def _run(self) -> None:
        next_tick = time.monotonic()
        next_heartbeat = next_tick
        # heartbeat by the wall clock: a board that cannot keep real time still says so
        heartbeat_period = 1.0 / HEARTBEAT_RATE_HZ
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
                self._handle_inbox(now)
                self._handle_uploads()
                self._watchdog(now)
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

    def _handle_inbox(self, now: float) -> None:
        while not self._inbox.empty():
            msg = self._inbox.get_nowait()
            base, _ = split_id(msg.arbitration_id)
            try:
                if base == SETPOINT_ID:
                    self._on_setpoint(codec.decode_setpoint(msg.data), now)
                else:
                    self._on_command(codec.decode_command(msg.data))
            except ProtocolError:
                self.malformed_frames += 1
                self.fault_flags |= FaultFlag.MALFORMED_FRAME

    def _on_setpoint(self, frame: codec.SetpointFrame, now: float) -> None:
        last = self._last_setpoint_sequence
        if last is not None and frame.sequence != (last + 1) & 0xFF:
            self.setpoint_gaps += 1
            self.fault_flags |= FaultFlag.SETPOINT_SEQUENCE
        self._last_setpoint_sequence = frame.sequence
        self._last_setpoint_at = now
        if self.enabled:
            self.step_frequency_hz = frame.step_frequency_hz
            self.state = BoardState.WALKING if frame.step_frequency_hz else BoardState.READY

    def _watchdog(self, now: float) -> None:
        # the set-point stream feeds the watchdog; silence halts a walking board
        last = self._last_setpoint_at
        if self.step_frequency_hz != 0.0 and (last is None or now - last > self.watchdog_s):
            self.watchdog_trips += 1
            self.last_watchdog_delay_s = None if last is None else now - last
            self.step_frequency_hz = 0.0
            self.fault_flags |= FaultFlag.WATCHDOG
            if self.enabled:
                self.state = BoardState.READY

    def _on_command(self, frame: codec.CommandFrame) -> None:
        result = CommandResult.OK
        command = frame.command
        if command is Command.ENABLE:
            if self.state is BoardState.FAULT:
                result = CommandResult.FAULT_ACTIVE
            elif self.tables[self.active_bank] is None:
                result = CommandResult.NO_TABLE  # never enable without a verified table
            elif not self.enabled:
                self.state = BoardState.READY
        elif command is Command.DISABLE:
            self.step_frequency_hz = 0.0
            if self.state is not BoardState.FAULT:
                self.state = BoardState.IDLE
        elif command is Command.STOP:
            self.step_frequency_hz = 0.0
            if self.enabled:
                self.state = BoardState.READY
        elif command is Command.ESTOP:
            self.step_frequency_hz = 0.0
            self.state = BoardState.FAULT
            self.fault_flags |= FaultFlag.ESTOP
        elif command is Command.ZERO_POSITION:
            self.zero_offset = self._raw_counts
            self.position_counts = 0
        elif command is Command.ACTIVATE_BANK:
            result = self._activate(frame.argument)
        elif command is Command.CLEAR_FAULT:
            self.fault_flags = FaultFlag.NONE
            if self.state is BoardState.FAULT:
                self.state = BoardState.IDLE
        self._send(COMMAND_ACK_ID, codec.encode_command_ack(
            codec.CommandAck(command, frame.token, result, self.state)))
        if command is Command.ACTIVATE_BANK and result is CommandResult.OK:
            self._heartbeat()  # report a switch (or the pending one) without delay

    def _activate(self, bank: int) -> CommandResult:
        if bank not in (0, 1):
            return CommandResult.BAD_BANK
        if self.tables[bank] is None:
            return CommandResult.NO_TABLE
        if bank == self.active_bank:
            self.pending_bank = None
        elif self.state is BoardState.WALKING and self.step_frequency_hz != 0.0:
            self.pending_bank = bank  # switched in at the next cycle boundary
        else:
            self.active_bank, self.pending_bank = bank, None
            self.bank_switches.append((bank, self.alpha_rad))
        return CommandResult.OK

    def _handle_uploads(self) -> None:
        stack = self._isotp
        while stack is not None and stack.available():
            payload = stack.recv()
            if payload is None:
                break
            bank, length, crc = peek_bank(payload) or 0, 0, 0
            try:
                if self.reject_uploads is not None:
                    raise TransferRejected(self.reject_uploads, "fault injection")
                transfer = decode_transfer(payload)
                bank, length, crc = transfer.bank, transfer.table_length, transfer.crc32
                if bank == self.pending_bank:
                    raise TransferRejected(UploadStatus.BUSY, "bank waits to be switched in")
                if bank == self.active_bank and self.enabled:
                    raise TransferRejected(UploadStatus.BANK_ACTIVE, "bank in use")
            except TransferRejected as rejection:
                self.uploads_rejected += 1
                status = rejection.status
            else:
                v_full = max(abs(v) for v in self.voltage_range)
                self.tables[bank] = transfer.codes.astype(np.float64) * (v_full / 32767.0)
                self.table_crcs[bank] = crc
                self.uploads_accepted += 1
                status = UploadStatus.ACCEPTED
            self._send(UPLOAD_RESULT_ID, codec.encode_upload_result(
                codec.UploadResultFrame(status, bank if bank in (0, 1) else 0, length, crc)))

    def _advance(self) -> None:
        n = self.samples_per_tick
        dt = 1.0 / SAMPLE_RATE_HZ
        alpha: npt.NDArray[np.float64] = self.alpha_rad + (
            TWO_PI * self.step_frequency_hz * dt
        ) * np.arange(1, n + 1, dtype=np.float64)
        switched = False
        volts = np.zeros((4, n))
        if self.enabled:
            active = self.tables[self.active_bank]
            assert active is not None  # enabled implies a verified active table
            volts = sample_tables(active, alpha)
            pending = self.pending_bank
            if pending is not None:
                # switch all four channels where alpha crosses a multiple of 2π
                cycles = np.floor(np.concatenate(([self.alpha_rad], alpha)) / TWO_PI)
                crossing = np.flatnonzero(np.diff(cycles) != 0)
                if crossing.size:
                    first = int(crossing[0])
                    new = self.tables[pending]
                    assert new is not None
                    volts[:, first:] = sample_tables(new, alpha[first:])
                    self.active_bank, self.pending_bank = pending, None
                    self.bank_switches.append((pending, float(alpha[first])))
                    switched = True
            low, high = self.voltage_range
            if volts.min() < low or volts.max() > high:
                self.fault_flags |= FaultFlag.VOLTAGE_CLAMPED
                np.clip(volts, low, high, out=volts)
        chunk = self._plant.step(volts)
        raw_counts = np.asarray(chunk.encoder_counts, dtype=np.int64)
        counts = raw_counts - self.zero_offset
        seq = self.sample_index + np.arange(n, dtype=np.int64)
        self.alpha_rad = float(alpha[-1])
        self.sample_index += n
        self._raw_counts = int(raw_counts[-1])
        self.position_counts = int(counts[-1])
        self._stream(seq, np.rint(alpha / ALPHA_SCALE_RAD).astype(np.int64), counts)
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
        self._send(STATUS_ID, codec.encode_status(codec.StatusFrame(
            state=self.state, active_bank=self.active_bank,
            activation_pending=self.pending_bank is not None,
            banks_valid=(self.tables[0] is not None, self.tables[1] is not None),
            fault_flags=self.fault_flags, table_crc=self.table_crcs[self.active_bank],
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
