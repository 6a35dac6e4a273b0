"""Records the client hands out: the board's status, upload and selection results, counters."""

from __future__ import annotations

from dataclasses import dataclass, field

from piezo_ilc.drivers.protocol.constants import BoardState, FaultFlag, HoldMode, SegmentRefusal
from piezo_ilc.drivers.protocol.selection import BankContent
from piezo_ilc.drivers.protocol.tables import knot_hz


@dataclass(frozen=True)
class BankStatus:
    """What one bank holds, from the heartbeat's BANK_STATUS frame."""

    bank: int
    valid: bool
    table_length: int  # entries per channel, 0 when empty
    knot_code: int  # knot in units of KNOT_SCALE_HZ, 0: no knot (any f)
    crc32: int  # CRC32 of the bank's data bytes

    @property
    def knot_hz(self) -> float | None:
        return knot_hz(self.knot_code)

    @property
    def content(self) -> BankContent | None:
        """The bank as the selection CRC sees it (None when empty)."""
        return BankContent(self.crc32, self.knot_code) if self.valid else None


@dataclass(frozen=True)
class SelectionStatus:
    """The heartbeat's SELECTION_STATUS: the pending selection if any, else the running one.

    ``alpha_rad``: pending: where it will take over; running: the α of its first sample.
    ``token``: of the SELECT that asked for it; ``switch_count``: selections that took over
    since power-up, modulo 256.
    """

    pending: bool
    selection: tuple[int, int] | None
    token: int
    alpha_rad: float
    switch_count: int


@dataclass(frozen=True)
class QueueStatus:
    """The heartbeat's QUEUE_STATUS: the board's motion queue (counters modulo 256)."""

    protocol_version: int
    depth: int  # segments queued, the running one included
    hold_mode: HoldMode
    last_refusal: SegmentRefusal
    lead_s: float  # board now .. the end of its queue (0: empty)
    segments_accepted: int
    segments_refused: int
    underruns: int
    host_timeouts: int


@dataclass(frozen=True)
class ControlledStop:
    """A stop the board made on its own, seen in its heartbeat counters: between board
    times ``since_s`` (the previous heartbeat) and ``seen_s`` (the one that showed it)."""

    cause: str  # "underrun" or "host timeout"
    since_s: float
    seen_s: float


@dataclass(frozen=True)
class BoardStatus:
    """The board's latest heartbeat (STATUS with its motion, position, bank and selection
    parts)."""

    state: BoardState
    fault_flags: FaultFlag
    selection: tuple[int, int] | None  # running (low, high) banks, None: no selection yet
    selection_crc: int  # drivers.protocol.selection.selection_crc of it (0 without one)
    selection_pending: bool
    banks: tuple[BankStatus, ...]  # banks 0, 1, 2
    selection_status: SelectionStatus
    alpha_rad: float
    step_frequency_hz: float
    position_counts: int
    time: float  # board clock [s]
    malformed_frames: int  # as counted by the board, modulo 256
    queue: QueueStatus | None = None  # None: the board sent no QUEUE_STATUS (version 2)

    @property
    def banks_valid(self) -> tuple[bool, ...]:
        return tuple(bank.valid for bank in self.banks)

    @property
    def estopped(self) -> bool:
        """The board's e-stop latch is set (ESTOP bit or state FAULT)."""
        return FaultFlag.ESTOP in self.fault_flags or self.state is BoardState.FAULT


@dataclass(frozen=True)
class UploadResult:
    """A table upload the board accepted and a heartbeat then confirmed."""

    bank: int
    crc32: int
    knot_hz: float | None
    frames_sent: int
    duration_s: float  # first frame sent .. confirmed by a heartbeat
    confirm_s: float  # the board's ACCEPTED .. the confirming heartbeat
    table_length: int


@dataclass(frozen=True)
class SelectionResult:
    """A selection running on the board, as a heartbeat showed it."""

    selection: tuple[int, int]
    crc32: int  # selection CRC the heartbeat reported (= the one the host computed)
    token: int
    switch_alpha_rad: float  # α of the first sample under the new selection
    requested_alpha_rad: float | None  # the angle asked for (None: next cycle boundary)
    duration_s: float  # SELECT sent .. the heartbeat showing it running


@dataclass(frozen=True)
class ClientStats:
    samples_received: int = 0
    samples_lost: int = 0
    telemetry_frames: int = 0
    malformed_frames: int = 0
    status_frames: int = 0
    incomplete_heartbeats: int = 0  # a STATUS without all its parts since the previous one
    resyncs: int = 0
    board_resets: int = 0
    batches_dropped: int = 0
    segments_sent: int = 0
    bus_errors: int = 0
    isotp_errors: int = 0
    foreign_upload_results: int = 0  # verdicts not matching the transfer in flight
    stale_upload_results: int = 0  # verdicts before the transfer's flow control (cut-off's)
    uploads_unconfirmed: int = 0
    upload_retries: int = 0  # transfers sent again after a late flow control
    table_mismatches: int = 0  # heartbeats starting a run of a selection CRC not activated
    estops_seen: int = 0  # e-stop latches seen set (from any node)


@dataclass
class Counters:
    values: dict[str, int] = field(default_factory=lambda: dict.fromkeys(
        ClientStats.__dataclass_fields__, 0))

    def add(self, name: str, amount: int = 1) -> None:
        self.values[name] += amount
