"""Identifiers, enumerations and fixed rates of the board protocol (see PROTOCOL.md).

An 11-bit identifier is ``function << 4 | node_id``: the high seven bits say what the
frame is, the low four bits which board (node id 0..15) it comes from or goes to. Lower
identifiers win arbitration, so commands (e-stop) beat telemetry.
"""

from __future__ import annotations

import math
from enum import IntEnum, IntFlag

# The protocol this package speaks (QUEUE_STATUS.protocol_version; version 2 boards send no
# QUEUE_STATUS at all).
PROTOCOL_VERSION = 3

NODE_COUNT = 16
NODE_MASK = 0x00F

# Base identifiers (node 0); node n uses base + n. Must match piezo_board.dbc.
COMMAND_ID = 0x100
COMMAND_ACK_ID = 0x110
SELECT_ID = 0x120
# 0x200 carried SETPOINT (the 50 Hz f_alpha stream) in protocol version 2; retired in
# version 3: a frame there is malformed to a version-3 board.
RETIRED_SETPOINT_ID = 0x200
SEGMENT_ID = 0x210
HOLD_ID = 0x220
MOTION_CONFIG_ID = 0x230
HOST_ALIVE_ID = 0x240
STATUS_ID = 0x300
STATUS_MOTION_ID = 0x310
STATUS_POSITION_ID = 0x320
BANK_STATUS_ID = 0x330
SELECTION_STATUS_ID = 0x340
QUEUE_STATUS_ID = 0x350
TELEMETRY_ID = 0x400
TELEMETRY_FD_ID = 0x410
UPLOAD_RESULT_ID = 0x500
# Table transfer (ISO-TP). Like telemetry, each identifier has one frame format, so a DBC
# (one length and format per identifier) describes every frame: 8-byte classic frames on
# 0x600/0x610, 64-byte CAN FD frames on 0x620/0x630.
ISOTP_HOST_TO_BOARD_ID = 0x600
ISOTP_BOARD_TO_HOST_ID = 0x610
ISOTP_FD_HOST_TO_BOARD_ID = 0x620
ISOTP_FD_BOARD_TO_HOST_ID = 0x630

# Board sample clock: the plant, the encoder and the telemetry sequence run at this rate.
SAMPLE_RATE_HZ = 10_000
# Classic CAN cannot carry 10 kHz one sample per frame (about 7 kHz of 8-byte frames fill
# 1 Mbit/s), so classic telemetry sends one sample from each block of 10 (indices 10k ..
# 10k+9): 1 kHz, about 12 % bus load. The sample's offset in its block is pseudo-random
# (dithered), so an f_alpha dividing 1 kHz does not see the same angles every cycle.
TELEMETRY_CLASSIC_DECIMATION = 10
# Samples in one 64-byte CAN FD telemetry frame (8-byte header + 7 x 8 bytes).
TELEMETRY_FD_SAMPLES = 7
# Heartbeat rate of the board: STATUS_POSITION, STATUS_MOTION, one BANK_STATUS per bank,
# SELECTION_STATUS, QUEUE_STATUS, then STATUS (which completes it), every period.
HEARTBEAT_RATE_HZ = 20.0
HEARTBEAT_FRAMES = 8

# Angle scaling shared by status and telemetry: 2^16 units per cycle.
ALPHA_UNITS_PER_CYCLE = 65536
ALPHA_SCALE_RAD = 2.0 * math.pi / ALPHA_UNITS_PER_CYCLE
STATUS_FREQUENCY_SCALE_HZ = 1e-3

# Motion segments (SEGMENT): start on the board's sample clock modulo 2^24 ticks (1677.7 s:
# the board takes the representative nearest its own clock), duration in ticks, the end
# f_alpha in units of 1e-4 Hz (0.2 nm of travel per second of error at kappa = 0.3 um/rad).
SEGMENT_START_MODULUS = 1 << 24
SEGMENT_MAX_TICKS = (1 << 16) - 1  # 6.55 s
SEGMENT_FREQUENCY_SCALE_HZ = 1e-4
# Segments the board queues (each up to 6.55 s: far more than a second of any motion).
SEGMENT_QUEUE_CAPACITY = 32
# HOLD: the correction limit in units of 0.25 Hz (6 bits: up to 15.75 Hz).
HOLD_CORRECTION_SCALE_HZ = 0.25
HOLD_CORRECTION_MAX_HZ = 63 * HOLD_CORRECTION_SCALE_HZ
# MOTION_CONFIG: deceleration of a controlled stop in units of 0.1 Hz/s; the host liveness
# timeout in ms. A board starts with these (and falls back to them after a reset).
DECELERATION_SCALE_HZ_PER_S = 0.1
DEFAULT_DECELERATION_HZ_PER_S = 200.0
DEFAULT_HOST_TIMEOUT_S = 1.0

# Wrap moduli of the compact telemetry fields (raw units).
CLASSIC_SEQUENCE_MODULUS = 1 << 16
CLASSIC_ALPHA_MODULUS = 1 << 24  # 256 cycles
CLASSIC_COUNTS_MODULUS = 1 << 24
FD_SEQUENCE_MODULUS = 1 << 32
FD_ALPHA_MODULUS = 1 << 32  # 65536 cycles
FD_COUNTS_MODULUS = 1 << 32

# Largest |f_alpha| the protocol carries: classic telemetry at 1 kHz must see alpha advance
# by less than half its 256-cycle wrap between frames; 200 Hz is far above the 21 Hz used.
MAX_STEP_FREQUENCY_HZ = 200.0

# DAC scaling of the tables: code = round(V / DAC_FULL_SCALE_V * DAC_CODE_MAX), symmetric.
DAC_FULL_SCALE_V = 250.0
DAC_CODE_MAX = 32767
# Encoder: sin/cos with a 0.5 µm signal period, interpolated to 4096 counts per period.
ENCODER_PERIOD_M = 0.5e-6
ENCODER_COUNTS_PER_PERIOD = 4096
METRES_PER_COUNT = ENCODER_PERIOD_M / ENCODER_COUNTS_PER_PERIOD

# Table transfers (ISO-TP payload = 20-byte header of format version 2 + 4 x L int16
# little-endian; the 16-byte header of version 1 is still accepted).
TABLE_CHANNELS = 4
TABLE_MIN_LENGTH = 256
TABLE_MAX_LENGTH = 4096
# Three banks: the board blends two of them (a selection) while the host writes the third.
TABLE_BANKS = 3
# The 2-bit bank fields of STATUS and SELECTION_STATUS say "no bank" with this value.
BANK_NONE = 3
# UPLOAD_RESULT.bank of a transfer cut off before its header arrived.
UPLOAD_BANK_UNKNOWN = 0xFF
# Knot frequencies (transfer header, BANK_STATUS) are integers of this many Hz; 0 = no knot.
KNOT_SCALE_HZ = 1e-4
KNOT_CODE_MAX = (1 << 24) - 1  # the 24-bit BANK_STATUS field; 1677 Hz > MAX_STEP_FREQUENCY_HZ
# Largest transfer: header version 2 (20 bytes) + 4 x 4096 x 2 bytes, above ISO-TP's classic
# 4095-byte limit, so both sides enable the 32-bit length escape (max_frame_size).
TRANSFER_HEADER_MAX_SIZE = 20
ISOTP_MAX_FRAME_SIZE = TRANSFER_HEADER_MAX_SIZE + TABLE_CHANNELS * TABLE_MAX_LENGTH * 2


class BoardState(IntEnum):
    """Board state machine (PROTOCOL.md, "State machine")."""

    IDLE = 0  # disabled: outputs at 0 V
    READY = 1  # enabled, f_alpha = 0: outputs held at the tables' values at alpha
    WALKING = 2  # enabled, f_alpha != 0
    FAULT = 3  # e-stop: outputs at 0 V until CLEAR_FAULT


class FaultFlag(IntFlag):
    """Latched fault bits of STATUS.fault_flags (cleared by CLEAR_FAULT)."""

    NONE = 0
    ESTOP = 1
    WATCHDOG = 2  # the host fell silent longer than its liveness timeout: controlled stop
    VOLTAGE_CLAMPED = 4  # a table value was outside the voltage range and was clamped
    MALFORMED_FRAME = 8
    SEGMENT_REFUSED = 16  # a motion segment was refused (late, queue full, not enabled)
    POWER_ON = 32  # set at power-up: tells the host the board (re)started
    UNDERRUN = 64  # the motion queue ran dry while walking: controlled stop


# Every fault bit the protocol defines (the STATUS bits above them are reserved, 0).
FAULT_FLAGS_DEFINED = FaultFlag(0b1111111)


class Command(IntEnum):
    """COMMAND.command; SELECT_BANKS is only ever echoed in COMMAND_ACK (the selection has
    its own frame, SELECT). Value 6 (ACTIVATE_BANK of protocol version 1) is retired."""

    ENABLE = 1
    DISABLE = 2
    STOP = 3
    ESTOP = 4
    ZERO_POSITION = 5
    CLEAR_FAULT = 7
    SELECT_BANKS = 8


class HoldMode(IntEnum):
    """HOLD.mode: what the board does with its encoder and the position target."""

    OFF = 0  # no position correction: f_alpha is the queue's alone
    AT_END = 1  # once the queue has ended at rest, servo the encoder onto the target
    TRACK = 2  # also track the queued motion's reference on the way (see PROTOCOL.md)


class SegmentRefusal(IntEnum):
    """QUEUE_STATUS.last_refusal: why the last refused SEGMENT was refused."""

    NONE = 0
    LATE = 1  # its start had passed when it arrived
    QUEUE_FULL = 2
    NOT_ENABLED = 3  # IDLE or FAULT: only an enabled board walks


class CommandResult(IntEnum):
    OK = 0
    UNKNOWN_COMMAND = 1
    NO_TABLE = 2  # enable without a running selection, or a selection of an empty bank
    FAULT_ACTIVE = 3
    BAD_BANK = 4
    BUSY = 5
    BAD_SELECTION = 6  # two banks whose knots are missing or not low < high


class UploadStatus(IntEnum):
    ACCEPTED = 0
    CRC_MISMATCH = 1
    BAD_LENGTH = 2
    BAD_HEADER = 3
    BANK_ACTIVE = 4  # the bank is in the running selection
    BUSY = 5  # the bank is in the pending selection (waiting to take over)
    INCOMPLETE = 6  # the transfer was cut off (stalled or lost frames)


def frame_id(base: int, node_id: int) -> int:
    """The identifier of message ``base`` for board ``node_id``."""
    if not 0 <= node_id < NODE_COUNT:
        raise ValueError(f"node id {node_id} outside 0..{NODE_COUNT - 1}")
    return base | node_id


def isotp_ids(*, fd: bool) -> tuple[int, int]:
    """(host -> board, board -> host) base identifiers of the table transfer."""
    if fd:
        return ISOTP_FD_HOST_TO_BOARD_ID, ISOTP_FD_BOARD_TO_HOST_ID
    return ISOTP_HOST_TO_BOARD_ID, ISOTP_BOARD_TO_HOST_ID


def split_id(arbitration_id: int) -> tuple[int, int]:
    """(base, node_id) of an 11-bit identifier."""
    return arbitration_id & ~NODE_MASK & 0x7FF, arbitration_id & NODE_MASK
