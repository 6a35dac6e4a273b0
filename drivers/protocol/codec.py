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
    FAULT_FLAGS_DEFINED,
    KNOT_CODE_MAX,
    MAX_STEP_FREQUENCY_HZ,
    TABLE_BANKS,
    TABLE_MAX_LENGTH,
    UPLOAD_BANK_UNKNOWN,
    BoardState,
    Command,
    CommandResult,
    FaultFlag,
    UploadStatus,
)
from piezo_ilc.drivers.protocol.errors import ProtocolError

DBC_NAME = "piezo_board.dbc"
_E = TypeVar("_E", BoardState, Command, CommandResult, UploadStatus)
# STATUS carries the fault bits as one signal each (named for the tools), in bit order.
FAULT_SIGNALS: tuple[tuple[str, FaultFlag], ...] = (
    ("fault_estop", FaultFlag.ESTOP),
    ("fault_watchdog", FaultFlag.WATCHDOG),
    ("fault_voltage_clamped", FaultFlag.VOLTAGE_CLAMPED),
    ("fault_malformed_frame", FaultFlag.MALFORMED_FRAME),
    ("fault_setpoint_sequence", FaultFlag.SETPOINT_SEQUENCE),
    ("fault_power_on", FaultFlag.POWER_ON),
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
class SetpointFrame:
    """Host -> board step frequency set-point with its rolling sequence counter."""

    step_frequency_hz: float
    sequence: int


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


def make_setpoint(step_frequency_hz: float, sequence: int) -> SetpointFrame:
    """Build a validated set-point frame (finite, within the protocol's range)."""
    if not math.isfinite(step_frequency_hz) or abs(step_frequency_hz) > MAX_STEP_FREQUENCY_HZ:
        raise ProtocolError(
            f"step frequency {step_frequency_hz!r} Hz outside ±{MAX_STEP_FREQUENCY_HZ} Hz"
        )
    return SetpointFrame(float(step_frequency_hz), sequence & 0xFF)


def encode_command(frame: CommandFrame) -> bytes:
    return _encode(
        "COMMAND",
        {"command": int(frame.command), "token": frame.token, "argument": frame.argument},
    )


def decode_command(data: bytes | bytearray) -> CommandFrame:
    raw = _decode("COMMAND", data)
    return CommandFrame(
        _enum(Command, raw["command"], "COMMAND.command"), int(raw["token"]),
        int(raw["argument"]),
    )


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


def encode_setpoint(frame: SetpointFrame) -> bytes:
    return _encode(
        "SETPOINT", {"step_frequency": frame.step_frequency_hz, "sequence": frame.sequence}
    )


def decode_setpoint(data: bytes | bytearray) -> SetpointFrame:
    raw = _decode("SETPOINT", data)
    frequency = float(raw["step_frequency"])
    if abs(frequency) > MAX_STEP_FREQUENCY_HZ:
        raise ProtocolError(f"SETPOINT: {frequency} Hz outside ±{MAX_STEP_FREQUENCY_HZ} Hz")
    return SetpointFrame(frequency, int(raw["sequence"]))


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
    low, high = int(raw["low"]), int(raw["high"])
    if not (0 <= low < TABLE_BANKS and 0 <= high < TABLE_BANKS):
        raise ProtocolError(f"SELECT: banks ({low}, {high})")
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
