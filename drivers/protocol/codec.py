"""Pure wire codec of the low-rate messages: bytes <-> frozen dataclasses, via the DBC.

Every encoder and decoder goes through cantools and ``piezo_board.dbc``, so the bus can
be read with standard tools. Decoders raise :class:`drivers.protocol.errors.ProtocolError` on a
wrong length or a value outside its enumeration; they never return half a message.
Telemetry, the one high-rate message, has its own numpy codec in ``telemetry.py``.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from functools import cache
from importlib import resources
from typing import Any, TypeVar

import cantools
import cantools.database

from piezo_ilc.drivers.protocol.constants import (
    ALPHA_SCALE_RAD,
    BANK_NONE,
    DECELERATION_SCALE_HZ_PER_S,
    FAULT_FLAGS_DEFINED,
    HOLD_CORRECTION_MAX_HZ,
    HOLD_CORRECTION_SCALE_HZ,
    KNOT_CODE_MAX,
    MAX_STEP_FREQUENCY_HZ,
    SEGMENT_FREQUENCY_SCALE_HZ,
    SEGMENT_MAX_TICKS,
    SEGMENT_QUEUE_CAPACITY,
    SEGMENT_START_MODULUS,
    TABLE_BANKS,
    TABLE_MAX_LENGTH,
    UPLOAD_BANK_UNKNOWN,
    BoardState,
    Command,
    CommandResult,
    FaultFlag,
    HoldMode,
    SegmentRefusal,
    UploadStatus,
)
from piezo_ilc.drivers.protocol.errors import ProtocolError

DBC_NAME = "piezo_board.dbc"
_E = TypeVar("_E", BoardState, Command, CommandResult, UploadStatus, HoldMode, SegmentRefusal)
# STATUS carries the fault bits as one signal each (named for the tools), in bit order.
FAULT_SIGNALS: tuple[tuple[str, FaultFlag], ...] = (
    ("fault_estop", FaultFlag.ESTOP),
    ("fault_watchdog", FaultFlag.WATCHDOG),
    ("fault_voltage_clamped", FaultFlag.VOLTAGE_CLAMPED),
    ("fault_malformed_frame", FaultFlag.MALFORMED_FRAME),
    ("fault_segment_refused", FaultFlag.SEGMENT_REFUSED),
    ("fault_power_on", FaultFlag.POWER_ON),
    ("fault_underrun", FaultFlag.UNDERRUN),
)
assert sum(int(flag) for _, flag in FAULT_SIGNALS) == int(FAULT_FLAGS_DEFINED)


@cache
def database() -> Any:
    """The protocol's cantools database, loaded once from the DBC next to this module."""
    text = resources.files("piezo_ilc.drivers.protocol").joinpath(DBC_NAME).read_text()
    return cantools.database.load_string(text, database_format="dbc", strict=True)


def _message(name: str) -> Any:
    return database().get_message_by_name(name)


def _encode(name: str, values: dict[str, int | float]) -> bytes:
    try:
        return bytes(_message(name).encode(values, scaling=True, strict=True))
    except (cantools.database.EncodeError, ValueError, KeyError) as exc:
        raise ProtocolError(f"cannot encode {name}: {exc}") from exc


def _encode_raw(name: str, raw: dict[str, int]) -> bytes:
    """Encode raw (unscaled) integers: wide fields (40-bit α, CRCs) keep every bit."""
    try:
        return bytes(_message(name).encode(raw, scaling=False, strict=True))
    except (cantools.database.EncodeError, ValueError, KeyError) as exc:
        raise ProtocolError(f"cannot encode {name}: {exc}") from exc


def _decode(name: str, data: bytes | bytearray, *, scaling: bool = True) -> dict[str, Any]:
    message = _message(name)
    if len(data) != message.length:
        raise ProtocolError(f"{name}: {len(data)} bytes, expected {message.length}")
    try:
        decoded: dict[str, Any] = message.decode(
            bytes(data), decode_choices=False, scaling=scaling
        )
    except (cantools.database.DecodeError, ValueError) as exc:
        raise ProtocolError(f"{name}: {exc}") from exc
    return decoded


def _enum(kind: type[_E], value: Any, name: str) -> _E:
    try:
        return kind(int(value))
    except ValueError as exc:
        raise ProtocolError(f"{name}: {value} is not a {kind.__name__}") from exc


@dataclass(frozen=True)
class CommandFrame:
    """Host -> board control command."""

    command: Command
    token: int
    argument: int = 0


@dataclass(frozen=True)
class CommandAck:
    """Board -> host acknowledgement of a :class:`CommandFrame`."""

    command: Command
    token: int
    result: CommandResult
    state: BoardState


@dataclass(frozen=True)
class SelectFrame:
    """Host -> board: run banks (low, high) from the angle ``switch_alpha_raw`` on.

    ``switch_alpha_raw``: unwrapped α in units of 2π/2^16 (STATUS_MOTION's scaling); None:
    at the next multiple of 2π in the direction of motion. A board not walking switches at
    once. The board acknowledges with COMMAND_ACK (command SELECT_BANKS, this token).
    """

    low: int
    high: int
    token: int
    switch_alpha_raw: int | None = None


@dataclass(frozen=True)
class SegmentFrame:
    """Host -> board timed motion segment (queued; PROTOCOL.md, "Motion queue").

    ``start_tick``: board sample index (100 µs ticks) modulo 2^24 where it starts;
    ``duration_ticks`` 1..65535; f_alpha ramps linearly from the plan's value at the start
    to ``end_hz`` (a multiple of 1e-4 Hz).
    """

    start_tick: int
    duration_ticks: int
    end_hz: float


@dataclass(frozen=True)
class HoldFrame:
    """Host -> board position hold or tracking on the board's encoder."""

    target_counts: int
    counts_per_cycle: int
    gain_per_s: int
    mode: HoldMode
    max_correction_hz: float


@dataclass(frozen=True)
class MotionConfigFrame:
    """Host -> board: controlled-stop deceleration [Hz/s] and host liveness timeout [s]
    (0: off)."""

    deceleration_hz_per_s: float
    host_timeout_s: float


@dataclass(frozen=True)
class QueueStatusFrame:
    """Board heartbeat, motion-queue part (protocol version 3 on)."""

    protocol_version: int
    queue_depth: int
    hold_mode: HoldMode
    last_refusal: SegmentRefusal
    queue_lead_s: float  # now .. the end of the queue (0: empty), saturating at 65.535 s
    segments_accepted: int  # modulo 256, as all the counters
    segments_refused: int
    underruns: int
    host_timeouts: int


@dataclass(frozen=True)
class StatusFrame:
    """Board heartbeat: state, faults, the running selection and its CRC.

    ``selection``: (low, high) banks of the running selection, None when there is none
    (after power-up); ``selection_crc`` is :func:`drivers.protocol.selection.selection_crc`
    of it (0 without one).
    """

    state: BoardState
    selection: tuple[int, int] | None
    selection_pending: bool
    fault_flags: FaultFlag
    selection_crc: int
    status_counter: int
    malformed_frames: int


@dataclass(frozen=True)
class BankStatusFrame:
    """Board heartbeat, one per bank: what the bank holds (empty: valid False, rest 0)."""

    bank: int
    valid: bool
    table_length: int  # entries per channel (0 when empty)
    knot_code: int  # knot in units of KNOT_SCALE_HZ, 0: no knot
    crc32: int  # CRC32 of the bank's data bytes


@dataclass(frozen=True)
class SelectionStatusFrame:
    """Board heartbeat: the pending selection when there is one, else the running one.

    ``alpha_raw``: pending: the angle where it takes over; running: the α of its first
    sample (where it took over). ``token``: of the SELECT that asked for it.
    ``switch_count``: selections that took over since power-up, modulo 256.
    """

    pending: bool
    selection: tuple[int, int] | None
    token: int
    alpha_raw: int
    switch_count: int


@dataclass(frozen=True)
class StatusMotionFrame:
    """Board heartbeat, motion part: unwrapped alpha and f_alpha in use."""

    alpha_rad: float
    step_frequency_hz: float


@dataclass(frozen=True)
class StatusPositionFrame:
    """Board heartbeat, position part: encoder counts and board clock."""

    position_counts: int
    board_time_s: float


@dataclass(frozen=True)
class UploadResultFrame:
    """Board -> host verdict on a table transfer."""

    status: UploadStatus
    bank: int
    table_length: int
    crc32: int


def make_command(command: Command, token: int, argument: int = 0) -> CommandFrame:
    """Build a validated command frame (token and argument are bytes)."""
    if not (0 <= token <= 0xFF and 0 <= argument <= 0xFF):
        raise ProtocolError(f"token {token} / argument {argument} outside 0..255")
    if Command(command) is Command.SELECT_BANKS:
        raise ProtocolError("SELECT_BANKS travels in its own SELECT frame (make_select)")
    return CommandFrame(Command(command), token, argument)


def make_select(low: int, high: int, token: int,
                switch_alpha_rad: float | None = None) -> SelectFrame:
    """Build a validated SELECT frame (banks 0..2, token a byte, a finite 40-bit angle)."""
    if not (0 <= low < TABLE_BANKS and 0 <= high < TABLE_BANKS):
        raise ProtocolError(f"banks ({low}, {high}) outside 0..{TABLE_BANKS - 1}")
    if not 0 <= token <= 0xFF:
        raise ProtocolError(f"token {token} outside 0..255")
    raw = None
    if switch_alpha_rad is not None:
        if not math.isfinite(switch_alpha_rad):
            raise ProtocolError(f"switch angle {switch_alpha_rad!r} is not finite")
        raw = round(switch_alpha_rad / ALPHA_SCALE_RAD)
        if not -(1 << 39) <= raw < (1 << 39):
            raise ProtocolError(f"switch angle {switch_alpha_rad} rad outside the 40-bit range")
    return SelectFrame(low, high, token, raw)


def quantize_step_frequency(hz: float) -> float:
    """``hz`` as a SEGMENT carries it (a multiple of 1e-4 Hz): plan with what the board runs."""
    return round(hz / SEGMENT_FREQUENCY_SCALE_HZ) * SEGMENT_FREQUENCY_SCALE_HZ


def make_segment(start_tick: int, duration_ticks: int, end_hz: float) -> SegmentFrame:
    """Build a validated SEGMENT (start wrapped to 24 bits, 1..65535 ticks, |f| <= 200 Hz)."""
    if not (math.isfinite(end_hz) and abs(end_hz) <= MAX_STEP_FREQUENCY_HZ):
        raise ProtocolError(f"segment end frequency {end_hz!r} Hz outside ±"
                            f"{MAX_STEP_FREQUENCY_HZ} Hz")
    if not 1 <= duration_ticks <= SEGMENT_MAX_TICKS:
        raise ProtocolError(f"segment duration {duration_ticks} ticks outside 1.."
                            f"{SEGMENT_MAX_TICKS}")
    return SegmentFrame(int(start_tick) % SEGMENT_START_MODULUS, int(duration_ticks),
                        quantize_step_frequency(float(end_hz)))


def make_hold(target_counts: int, counts_per_cycle: int, gain_per_s: int, mode: HoldMode,
              max_correction_hz: float) -> HoldFrame:
    """Build a validated HOLD frame (the correction limit rounded down to 0.25 Hz)."""
    if not -(1 << 31) <= target_counts < (1 << 31):
        raise ProtocolError(f"hold target {target_counts} counts outside 32 bits")
    if not 1 <= counts_per_cycle <= 0xFFFF:
        raise ProtocolError(f"counts per cycle {counts_per_cycle} outside 1..65535")
    if not 0 <= gain_per_s <= 0xFF:
        raise ProtocolError(f"hold gain {gain_per_s} 1/s outside 0..255")
    if not (math.isfinite(max_correction_hz) and max_correction_hz >= 0.0):
        raise ProtocolError(f"hold correction limit {max_correction_hz!r} Hz must be >= 0")
    limit = min(max_correction_hz, HOLD_CORRECTION_MAX_HZ)
    limit = math.floor(limit / HOLD_CORRECTION_SCALE_HZ) * HOLD_CORRECTION_SCALE_HZ
    return HoldFrame(int(target_counts), int(counts_per_cycle), int(gain_per_s),
                     HoldMode(mode), limit)


def make_motion_config(deceleration_hz_per_s: float, host_timeout_s: float) -> MotionConfigFrame:
    """Build a validated MOTION_CONFIG (0.1 Hz/s and 1 ms resolution)."""
    if not (math.isfinite(deceleration_hz_per_s)
            and 0.0 <= deceleration_hz_per_s <= 0xFFFF * DECELERATION_SCALE_HZ_PER_S):
        raise ProtocolError(f"deceleration {deceleration_hz_per_s!r} Hz/s outside 0..6553.5")
    if not (math.isfinite(host_timeout_s) and 0.0 <= host_timeout_s <= 65.535):
        raise ProtocolError(f"host timeout {host_timeout_s!r} s outside 0..65.535 s")
    return MotionConfigFrame(
        round(deceleration_hz_per_s / DECELERATION_SCALE_HZ_PER_S) * DECELERATION_SCALE_HZ_PER_S,
        round(host_timeout_s * 1000.0) / 1000.0)


def encode_command(frame: CommandFrame) -> bytes:
    return _encode(
        "COMMAND",
        {"command": int(frame.command), "token": frame.token, "argument": frame.argument},
    )


def decode_command(data: bytes | bytearray) -> CommandFrame:
    raw = _decode("COMMAND", data)
    command = _enum(Command, raw["command"], "COMMAND.command")
    if command is Command.SELECT_BANKS:  # only ever echoed in COMMAND_ACK (DBC range 1..7)
        raise ProtocolError("COMMAND.command: 8 (SELECT_BANKS) travels in SELECT")
    return CommandFrame(command, int(raw["token"]), int(raw["argument"]))


def encode_command_ack(frame: CommandAck) -> bytes:
    return _encode(
        "COMMAND_ACK",
        {"command": int(frame.command), "token": frame.token, "result": int(frame.result),
         "state": int(frame.state)},
    )


def decode_command_ack(data: bytes | bytearray) -> CommandAck:
    raw = _decode("COMMAND_ACK", data)
    return CommandAck(
        _enum(Command, raw["command"], "COMMAND_ACK.command"),
        int(raw["token"]),
        _enum(CommandResult, raw["result"], "COMMAND_ACK.result"),
        _enum(BoardState, raw["state"], "COMMAND_ACK.state"),
    )


def encode_segment(frame: SegmentFrame) -> bytes:
    code = round(frame.end_hz / SEGMENT_FREQUENCY_SCALE_HZ)
    return _encode_raw("SEGMENT", {"start_time": frame.start_tick,
                                   "duration": frame.duration_ticks, "end_frequency": code})


def decode_segment(data: bytes | bytearray) -> SegmentFrame:
    raw = _decode("SEGMENT", data, scaling=False)
    end_hz = int(raw["end_frequency"]) * SEGMENT_FREQUENCY_SCALE_HZ
    if abs(end_hz) > MAX_STEP_FREQUENCY_HZ:
        raise ProtocolError(f"SEGMENT: {end_hz} Hz outside ±{MAX_STEP_FREQUENCY_HZ} Hz")
    if int(raw["duration"]) == 0:
        raise ProtocolError("SEGMENT: duration 0")
    return SegmentFrame(int(raw["start_time"]), int(raw["duration"]), end_hz)


def encode_hold(frame: HoldFrame) -> bytes:
    return _encode_raw("HOLD", {
        "target_counts": frame.target_counts, "counts_per_cycle": frame.counts_per_cycle,
        "gain": frame.gain_per_s, "mode": int(frame.mode),
        "max_correction": round(frame.max_correction_hz / HOLD_CORRECTION_SCALE_HZ)})


def decode_hold(data: bytes | bytearray) -> HoldFrame:
    raw = _decode("HOLD", data, scaling=False)
    mode = _enum(HoldMode, raw["mode"], "HOLD.mode")
    if mode is not HoldMode.OFF and int(raw["counts_per_cycle"]) == 0:
        raise ProtocolError("HOLD: counts_per_cycle 0 with the hold on")
    return HoldFrame(int(raw["target_counts"]), int(raw["counts_per_cycle"]), int(raw["gain"]),
                     mode, int(raw["max_correction"]) * HOLD_CORRECTION_SCALE_HZ)


def encode_motion_config(frame: MotionConfigFrame) -> bytes:
    return _encode_raw("MOTION_CONFIG", {
        "deceleration": round(frame.deceleration_hz_per_s / DECELERATION_SCALE_HZ_PER_S),
        "host_timeout": round(frame.host_timeout_s * 1000.0)})


def decode_motion_config(data: bytes | bytearray) -> MotionConfigFrame:
    raw = _decode("MOTION_CONFIG", data, scaling=False)
    return MotionConfigFrame(int(raw["deceleration"]) * DECELERATION_SCALE_HZ_PER_S,
                             int(raw["host_timeout"]) / 1000.0)


def encode_host_alive(counter: int) -> bytes:
    return _encode_raw("HOST_ALIVE", {"counter": counter & 0xFF})


def decode_host_alive(data: bytes | bytearray) -> int:
    return int(_decode("HOST_ALIVE", data, scaling=False)["counter"])


def encode_queue_status(frame: QueueStatusFrame) -> bytes:
    if not 0 <= frame.queue_depth <= SEGMENT_QUEUE_CAPACITY:
        raise ProtocolError(f"cannot encode QUEUE_STATUS: depth {frame.queue_depth}")
    lead_ms = min(0xFFFF, max(0, round(frame.queue_lead_s * 1000.0)))
    return _encode_raw("QUEUE_STATUS", {
        "protocol_version": frame.protocol_version, "queue_depth": frame.queue_depth,
        "hold_mode": int(frame.hold_mode), "last_refusal": int(frame.last_refusal),
        "queue_lead": lead_ms, "segments_accepted": frame.segments_accepted & 0xFF,
        "segments_refused": frame.segments_refused & 0xFF, "underruns": frame.underruns & 0xFF,
        "host_timeouts": frame.host_timeouts & 0xFF})


def decode_queue_status(data: bytes | bytearray) -> QueueStatusFrame:
    raw = _decode("QUEUE_STATUS", data, scaling=False)
    depth = int(raw["queue_depth"])
    if depth > SEGMENT_QUEUE_CAPACITY:
        raise ProtocolError(f"QUEUE_STATUS: depth {depth} above {SEGMENT_QUEUE_CAPACITY}")
    return QueueStatusFrame(
        int(raw["protocol_version"]), depth, _enum(HoldMode, raw["hold_mode"], "QUEUE_STATUS"),
        _enum(SegmentRefusal, raw["last_refusal"], "QUEUE_STATUS.last_refusal"),
        int(raw["queue_lead"]) / 1000.0, int(raw["segments_accepted"]),
        int(raw["segments_refused"]), int(raw["underruns"]), int(raw["host_timeouts"]))


def _bank_pair(low: int, high: int, name: str) -> tuple[int, int] | None:
    if low == BANK_NONE and high == BANK_NONE:
        return None
    if low == BANK_NONE or high == BANK_NONE:
        raise ProtocolError(f"{name}: selection ({low}, {high}) names one bank only")
    return low, high


def _pair_fields(selection: tuple[int, int] | None) -> tuple[int, int]:
    return (BANK_NONE, BANK_NONE) if selection is None else selection


def encode_status(frame: StatusFrame) -> bytes:
    low, high = _pair_fields(frame.selection)
    values: dict[str, int | float] = {
        "state": int(frame.state),
        "selection_pending": int(frame.selection_pending),
        "selection_low": low,
        "selection_high": high,
        "selection_crc": frame.selection_crc,
        "status_counter": frame.status_counter & 0xFF,
        "malformed_frames": frame.malformed_frames & 0xFF,
    }
    if frame.fault_flags & ~FAULT_FLAGS_DEFINED:
        raise ProtocolError(f"cannot encode STATUS: unknown fault bits {int(frame.fault_flags):#x}")
    for name, flag in FAULT_SIGNALS:
        values[name] = int(flag in frame.fault_flags)
    return _encode("STATUS", values)


def decode_status(data: bytes | bytearray) -> StatusFrame:
    raw = _decode("STATUS", data)
    if data[1] & ~int(FAULT_FLAGS_DEFINED):
        raise ProtocolError(f"STATUS: unknown fault bits {data[1]:#x}")
    flags = FaultFlag.NONE
    for name, flag in FAULT_SIGNALS:
        if raw[name]:
            flags |= flag
    return StatusFrame(
        state=_enum(BoardState, raw["state"], "STATUS.state"),
        selection=_bank_pair(int(raw["selection_low"]), int(raw["selection_high"]), "STATUS"),
        selection_pending=bool(raw["selection_pending"]),
        fault_flags=flags,
        selection_crc=int(raw["selection_crc"]),
        status_counter=int(raw["status_counter"]),
        malformed_frames=int(raw["malformed_frames"]),
    )


def encode_bank_status(frame: BankStatusFrame) -> bytes:
    length = frame.table_length
    if length and (length & (length - 1) or length > TABLE_MAX_LENGTH):
        raise ProtocolError(f"cannot encode BANK_STATUS: table length {length}")
    if not 0 <= frame.knot_code <= KNOT_CODE_MAX:
        raise ProtocolError(f"cannot encode BANK_STATUS: knot code {frame.knot_code}")
    raw = {"bank": frame.bank, "valid": int(frame.valid),
           "table_length_log2": length.bit_length() - 1 if length else 0,
           "knot": frame.knot_code, "data_crc": frame.crc32}
    return _encode_raw("BANK_STATUS", raw)


def decode_bank_status(data: bytes | bytearray) -> BankStatusFrame:
    raw = _decode("BANK_STATUS", data, scaling=False)
    bank, valid, log2 = int(raw["bank"]), bool(raw["valid"]), int(raw["table_length_log2"])
    if not 0 <= bank < TABLE_BANKS:
        raise ProtocolError(f"BANK_STATUS: bank {bank}")
    if log2 > TABLE_MAX_LENGTH.bit_length() - 1 or valid != (log2 > 0):
        raise ProtocolError(f"BANK_STATUS: valid {valid} with length 2^{log2}")
    return BankStatusFrame(bank, valid, 1 << log2 if log2 else 0, int(raw["knot"]),
                           int(raw["data_crc"]))


def encode_selection_status(frame: SelectionStatusFrame) -> bytes:
    low, high = _pair_fields(frame.selection)
    raw = {"pending": int(frame.pending), "low": low, "high": high, "token": frame.token,
           "alpha": frame.alpha_raw, "switch_count": frame.switch_count & 0xFF}
    return _encode_raw("SELECTION_STATUS", raw)


def decode_selection_status(data: bytes | bytearray) -> SelectionStatusFrame:
    raw = _decode("SELECTION_STATUS", data, scaling=False)
    selection = _bank_pair(int(raw["low"]), int(raw["high"]), "SELECTION_STATUS")
    if raw["pending"] and selection is None:
        raise ProtocolError("SELECTION_STATUS: a pending selection without banks")
    return SelectionStatusFrame(bool(raw["pending"]), selection, int(raw["token"]),
                                int(raw["alpha"]), int(raw["switch_count"]))


def encode_select(frame: SelectFrame) -> bytes:
    at_alpha = frame.switch_alpha_raw is not None
    raw = {"low": frame.low, "high": frame.high, "at_alpha": int(at_alpha), "token": frame.token,
           "switch_alpha": 0 if frame.switch_alpha_raw is None else frame.switch_alpha_raw}
    return _encode_raw("SELECT", raw)


def decode_select(data: bytes | bytearray) -> SelectFrame:
    raw = _decode("SELECT", data, scaling=False)
    # a bank outside 0..2 (the 2-bit field's 3) decodes: the board refuses it BAD_BANK
    low, high = int(raw["low"]), int(raw["high"])
    at_alpha = bool(raw["at_alpha"])
    if not at_alpha and raw["switch_alpha"] != 0:
        raise ProtocolError("SELECT: an angle without at_alpha")
    return SelectFrame(low, high, int(raw["token"]),
                       int(raw["switch_alpha"]) if at_alpha else None)


def encode_status_motion(frame: StatusMotionFrame) -> bytes:
    # alpha goes through the raw integer so a long run keeps its full 40-bit resolution
    raw = {
        "alpha": round(frame.alpha_rad / ALPHA_SCALE_RAD),
        "step_frequency": round(frame.step_frequency_hz * 1000.0),
    }
    return _encode_raw("STATUS_MOTION", raw)


def decode_status_motion(data: bytes | bytearray) -> StatusMotionFrame:
    raw = _decode("STATUS_MOTION", data, scaling=False)
    return StatusMotionFrame(
        alpha_rad=int(raw["alpha"]) * ALPHA_SCALE_RAD,
        step_frequency_hz=int(raw["step_frequency"]) * 1e-3,
    )


def encode_status_position(frame: StatusPositionFrame) -> bytes:
    raw = {
        "position_counts": frame.position_counts,
        "board_time": round(frame.board_time_s * 1000.0) & 0xFFFFFFFF,
    }
    return _encode_raw("STATUS_POSITION", raw)


def decode_status_position(data: bytes | bytearray) -> StatusPositionFrame:
    raw = _decode("STATUS_POSITION", data, scaling=False)
    return StatusPositionFrame(int(raw["position_counts"]), int(raw["board_time"]) * 1e-3)


def encode_upload_result(frame: UploadResultFrame) -> bytes:
    return _encode(
        "UPLOAD_RESULT",
        {"status": int(frame.status), "bank": frame.bank, "table_length": frame.table_length,
         "crc32": frame.crc32},
    )


def decode_upload_result(data: bytes | bytearray) -> UploadResultFrame:
    """``bank`` is 0..2, or UPLOAD_BANK_UNKNOWN for a transfer cut off before its header."""
    raw = _decode("UPLOAD_RESULT", data)
    bank = int(raw["bank"])
    if not (0 <= bank < TABLE_BANKS or bank == UPLOAD_BANK_UNKNOWN):
        raise ProtocolError(f"UPLOAD_RESULT: bank {bank}")
    return UploadResultFrame(
        _enum(UploadStatus, raw["status"], "UPLOAD_RESULT.status"), bank,
        int(raw["table_length"]), int(raw["crc32"]),
    )
