"""Records the client hands out: the board's status, upload results, counters."""

from __future__ import annotations

from dataclasses import dataclass, field

from piezo_ilc.drivers.protocol.constants import BoardState, FaultFlag


@dataclass(frozen=True)
class BoardStatus:
    """The board's latest heartbeat (STATUS with its motion and position parts)."""

    state: BoardState
    fault_flags: FaultFlag
    active_bank: int
    activation_pending: bool
    banks_valid: tuple[bool, bool]
    table_crc: int
    alpha_rad: float
    step_frequency_hz: float
    position_counts: int
    time: float  # board clock [s]
    malformed_frames: int  # as counted by the board, modulo 256


@dataclass(frozen=True)
class UploadResult:
    bank: int
    crc32: int
    frames_sent: int
    duration_s: float
    table_length: int


@dataclass(frozen=True)
class ClientStats:
    samples_received: int = 0
    samples_lost: int = 0
    telemetry_frames: int = 0
    malformed_frames: int = 0
    status_frames: int = 0
    resyncs: int = 0
    board_resets: int = 0
    batches_dropped: int = 0
    setpoints_sent: int = 0
    bus_errors: int = 0
    isotp_errors: int = 0


@dataclass
class Counters:
    values: dict[str, int] = field(default_factory=lambda: dict.fromkeys(
        ClientStats.__dataclass_fields__, 0))

    def add(self, name: str, amount: int = 1) -> None:
        self.values[name] += amount
