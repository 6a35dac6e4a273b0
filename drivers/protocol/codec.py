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
    MAX_STEP_FREQUENCY_HZ,
    TABLE_BANKS,
    BoardState,
    Command,
    CommandResult,
    FaultFlag,
    UploadStatus,
)
from piezo_ilc.drivers.protocol.errors import ProtocolError

DBC_NAME = "piezo_board.dbc"
_E = TypeVar("_E", BoardState, Command, CommandResult, UploadStatus)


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
class SetpointFrame:
    """Host -> board step frequency set-point with its rolling sequence counter."""

    step_frequency_hz: float
    sequence: int


@dataclass(frozen=True)
class StatusFrame:
    """Board heartbeat: state, faults, banks, active table CRC."""

    state: BoardState
    active_bank: int
    activation_pending: bool
    banks_valid: tuple[bool, bool]
    fault_flags: FaultFlag
    table_crc: int
    status_counter: int
    malformed_frames: int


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
    return CommandFrame(Command(command), token, argument)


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
        {"command": int(frame.command), "token": frame.token, "argument": frame.argument,
         "reserved": 0},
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


def encode_status(frame: StatusFrame) -> bytes:
    return _encode(
        "STATUS",
        {
            "state": int(frame.state),
            "active_bank": frame.active_bank,
            "activation_pending": int(frame.activation_pending),
            "bank0_valid": int(frame.banks_valid[0]),
            "bank1_valid": int(frame.banks_valid[1]),
            "fault_flags": int(frame.fault_flags),
            "table_crc": frame.table_crc,
            "status_counter": frame.status_counter & 0xFF,
            "malformed_frames": frame.malformed_frames & 0xFF,
        },
    )


def decode_status(data: bytes | bytearray) -> StatusFrame:
    raw = _decode("STATUS", data)
    flags = int(raw["fault_flags"])
    if flags & ~int(FaultFlag(0b111111)):
        raise ProtocolError(f"STATUS: unknown fault bits {flags:#x}")
    return StatusFrame(
        state=_enum(BoardState, raw["state"], "STATUS.state"),
        active_bank=int(raw["active_bank"]),
        activation_pending=bool(raw["activation_pending"]),
        banks_valid=(bool(raw["bank0_valid"]), bool(raw["bank1_valid"])),
        fault_flags=FaultFlag(flags),
        table_crc=int(raw["table_crc"]),
        status_counter=int(raw["status_counter"]),
        malformed_frames=int(raw["malformed_frames"]),
    )


def encode_status_motion(frame: StatusMotionFrame) -> bytes:
    # alpha goes through the raw integer so a long run keeps its full 40-bit resolution
    raw = {
        "alpha": round(frame.alpha_rad / ALPHA_SCALE_RAD),
        "step_frequency": round(frame.step_frequency_hz * 1000.0),
    }
    try:
        return bytes(_message("STATUS_MOTION").encode(raw, scaling=False, strict=True))
    except (cantools.database.EncodeError, ValueError) as exc:
        raise ProtocolError(f"cannot encode STATUS_MOTION: {exc}") from exc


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
    try:
        return bytes(_message("STATUS_POSITION").encode(raw, scaling=False, strict=True))
    except (cantools.database.EncodeError, ValueError) as exc:
        raise ProtocolError(f"cannot encode STATUS_POSITION: {exc}") from exc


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
    raw = _decode("UPLOAD_RESULT", data)
    bank = int(raw["bank"])
    if not 0 <= bank < TABLE_BANKS:
        raise ProtocolError(f"UPLOAD_RESULT: bank {bank}")
    return UploadResultFrame(
        _enum(UploadStatus, raw["status"], "UPLOAD_RESULT.status"), bank,
        int(raw["table_length"]), int(raw["crc32"]),
    )
