"""Table transfer format: the ISO-TP payload that carries one bank of waveform tables.

Layout of format version 2 (little-endian)::

    offset  size  field
    0       4     magic b"PZTB"
    4       1     format version (2)
    5       1     channels (4: c1 c2 s1 s2)
    6       1     bank (0, 1 or 2)
    7       1     sample format (0: int16 DAC codes)
    8       2     table length L (entries per channel, power of two 256..4096)
    10      2     reserved (0)
    12      4     CRC32 (zlib.crc32) of the data bytes
    16      4     knot: step frequency of the table in units of 1e-4 Hz (0: no knot, any f)
    20      8·L   data: channel-major int16 little-endian, c1[0..L), c2, s1, s2

Version 1 (the same without the knot: data at offset 16, banks 0/1) is still accepted as a
table without a knot.
"""

from __future__ import annotations

import struct
import zlib
from dataclasses import dataclass

import numpy as np
import numpy.typing as npt

from piezo_ilc.drivers.protocol.constants import (
    KNOT_CODE_MAX,
    KNOT_SCALE_HZ,
    MAX_STEP_FREQUENCY_HZ,
    TABLE_BANKS,
    TABLE_CHANNELS,
    TABLE_MAX_LENGTH,
    TABLE_MIN_LENGTH,
    UploadStatus,
)
from piezo_ilc.drivers.protocol.errors import ProtocolError

MAGIC = b"PZTB"
FORMAT_VERSION = 2
SAMPLE_FORMAT_INT16 = 0
HEADER_V1 = struct.Struct("<4sBBBBHHI")
HEADER = struct.Struct("<4sBBBBHHII")
HEADER_V1_SIZE = HEADER_V1.size  # 16
HEADER_SIZE = HEADER.size  # 20
# The largest knot a transfer may carry: the protocol's step-frequency range.
KNOT_MAX_CODE = min(KNOT_CODE_MAX, round(MAX_STEP_FREQUENCY_HZ / KNOT_SCALE_HZ))


class TransferRejected(ProtocolError):
    """A received transfer fails validation; ``status`` is the board's answer.

    ``bank``, ``table_length`` and ``crc32`` are what the board reports back: the bank and
    length the header claims (0 when unreadable) and the CRC32 the board computed over the
    data bytes it received (0 when not even a header arrived).
    """

    def __init__(self, status: UploadStatus, message: str, *, bank: int = 0,
                 table_length: int = 0, crc32: int = 0) -> None:
        self.status = status
        self.bank = bank
        self.table_length = table_length
        self.crc32 = crc32
        super().__init__(message)


def knot_code(knot_hz: float | None) -> int:
    """The wire integer of a knot frequency [Hz] (None: no knot, 0 on the wire)."""
    if knot_hz is None:
        return 0
    if not (np.isfinite(knot_hz) and knot_hz > 0):
        raise ProtocolError(f"knot frequency {knot_hz!r} Hz must be positive and finite")
    code = round(knot_hz / KNOT_SCALE_HZ)
    if not 1 <= code <= KNOT_MAX_CODE:
        raise ProtocolError(
            f"knot frequency {knot_hz} Hz outside {KNOT_SCALE_HZ}..{MAX_STEP_FREQUENCY_HZ} Hz"
        )
    return code


def knot_hz(code: int) -> float | None:
    """The knot frequency [Hz] of a wire integer (0: no knot)."""
    return None if code == 0 else code * KNOT_SCALE_HZ


def sample_tables(tables: npt.ArrayLike, alpha: npt.ArrayLike) -> npt.NDArray[np.float64]:
    """The board's output rule: tables (C, L) linearly interpolated at ``alpha``.

    Entry i sits at α_i = 2π·i/L and the tables are periodic (L − 1 interpolates towards
    entry 0), so any α, unwrapped or not, gives the same value as α mod 2π.

    Parameters
    ----------
    tables : array_like, shape (C, L)
        One row per channel (c1, c2, s1, s2 for the board), volts or codes.
    alpha : array_like, shape (N,)
        Commutation angles [rad], any range.

    Returns
    -------
    numpy.ndarray, shape (C, N)
    """
    values = np.asarray(tables, dtype=np.float64)
    length = values.shape[1]
    position = np.asarray(alpha, dtype=np.float64) * (length / (2.0 * np.pi))
    lower = np.floor(position)
    fraction = position - lower
    index = np.mod(lower.astype(np.int64), length)
    following = index + 1
    following[following == length] = 0
    result: npt.NDArray[np.float64] = (
        values[:, index] * (1.0 - fraction) + values[:, following] * fraction
    )
    return result


def blend_weight(
    step_frequency_hz: npt.ArrayLike, low_knot_hz: float, high_knot_hz: float
) -> npt.NDArray[np.float64]:
    """Weight of the high bank when the board blends two banks by the step frequency.

    The board's output at |f_α| between two knots f_lo < f_hi is the blend
    (1 − w)·T_lo(α) + w·T_hi(α), linear in ln|f_α|::

        w = clip((ln|f_α| − ln f_lo) / (ln f_hi − ln f_lo), 0, 1)

    so below the low knot (f_α = 0 included) the low bank runs alone, above the high knot
    the high bank. Equal knots (a single-bank selection) give w = 0.

    Parameters
    ----------
    step_frequency_hz : array_like
        f_α in use [Hz], either sign.
    low_knot_hz, high_knot_hz : float
        Knot frequencies of the two banks [Hz], 0 < low <= high.
    """
    if not (0.0 < low_knot_hz <= high_knot_hz and np.isfinite(high_knot_hz)):
        raise ValueError(f"need 0 < low knot <= high knot, got {low_knot_hz}, {high_knot_hz}")
    f = np.abs(np.asarray(step_frequency_hz, dtype=np.float64))
    if high_knot_hz == low_knot_hz:
        return np.zeros_like(f)
    with np.errstate(divide="ignore"):
        log_f = np.log(f)
    span = np.log(high_knot_hz) - np.log(low_knot_hz)
    weight: npt.NDArray[np.float64] = np.clip((log_f - np.log(low_knot_hz)) / span, 0.0, 1.0)
    return weight


@dataclass(frozen=True)
class TableTransfer:
    """One decoded and verified transfer: the bank, its (4, L) int16 codes and its knot."""

    bank: int
    codes: npt.NDArray[np.int16]
    crc32: int
    knot_code: int = 0  # 0: no knot (the table is meant for any f)

    @property
    def table_length(self) -> int:
        return int(self.codes.shape[1])

    @property
    def knot_hz(self) -> float | None:
        return knot_hz(self.knot_code)


def table_crc32(codes: npt.NDArray[np.int16]) -> int:
    """zlib.crc32 of the codes' little-endian int16 bytes in channel order c1 c2 s1 s2."""
    return zlib.crc32(np.ascontiguousarray(codes, dtype="<i2").tobytes()) & 0xFFFFFFFF


def validate_codes(codes: object) -> npt.NDArray[np.int16]:
    """Check a (4, L) table of DAC codes and return it as a C-contiguous int16 array."""
    if not isinstance(codes, np.ndarray):
        raise ProtocolError(f"tables must be a numpy array, got {type(codes).__name__}")
    if codes.ndim != 2 or codes.shape[0] != TABLE_CHANNELS:
        raise ProtocolError(f"tables must have shape (4, L), got {codes.shape}")
    length = codes.shape[1]
    if not (TABLE_MIN_LENGTH <= length <= TABLE_MAX_LENGTH and length & (length - 1) == 0):
        raise ProtocolError(
            f"table length {length} is not a power of two in "
            f"{TABLE_MIN_LENGTH}..{TABLE_MAX_LENGTH}"
        )
    if codes.dtype != np.int16:
        if not np.issubdtype(codes.dtype, np.integer):
            raise ProtocolError(f"tables must be int16 DAC codes, got dtype {codes.dtype}")
        if codes.min() < -32768 or codes.max() > 32767:
            raise ProtocolError("table codes outside the int16 range")
    return np.ascontiguousarray(codes, dtype=np.int16)


def encode_transfer(codes: npt.NDArray[np.int16], bank: int, *,
                    knot_hz: float | None = None) -> bytes:
    """The ISO-TP payload (format version 2) for uploading ``codes`` into ``bank``.

    ``knot_hz``: the step frequency the table is learned for (None: no knot, any f).
    """
    checked = validate_codes(codes)
    if not 0 <= bank < TABLE_BANKS:
        raise ProtocolError(f"bank {bank} outside 0..{TABLE_BANKS - 1}")
    data = checked.astype("<i2").tobytes()
    header = HEADER.pack(
        MAGIC, FORMAT_VERSION, TABLE_CHANNELS, bank, SAMPLE_FORMAT_INT16, checked.shape[1], 0,
        zlib.crc32(data) & 0xFFFFFFFF, knot_code(knot_hz),
    )
    return header + data


def _header_size(version: int) -> int | None:
    return {1: HEADER_V1_SIZE, 2: HEADER_SIZE}.get(version)


def peek_header(payload: bytes | bytearray) -> tuple[int, int] | None:
    """(bank, table length) a payload's header claims, or None when it is unreadable (its
    first 10 bytes, magic to length, are enough: a transfer cut off early has no more)."""
    if len(payload) < 10 or payload[:4] != MAGIC:
        return None
    return int(payload[6]), int.from_bytes(payload[8:10], "little")


def decode_transfer(payload: bytes | bytearray) -> TableTransfer:
    """Validate a received payload (header, length, CRC) and return its tables.

    Raises
    ------
    TransferRejected
        With the status the board answers (BAD_HEADER, BAD_LENGTH or CRC_MISMATCH) and
        the CRC32 the board computed over the data bytes it received.
    """
    version = payload[4] if len(payload) > 4 else 0
    size = _header_size(version)
    if size is None or len(payload) < size:
        raise TransferRejected(UploadStatus.BAD_HEADER,
                               f"{len(payload)}-byte transfer of version {version}")
    data = bytes(payload[size:])
    computed = zlib.crc32(data) & 0xFFFFFFFF
    if version == 1:
        magic, _, channels, bank, sample_format, length, _reserved, crc = HEADER_V1.unpack_from(
            payload)
        knot = 0
    else:
        magic, _, channels, bank, sample_format, length, _reserved, crc, knot = (
            HEADER.unpack_from(payload))
    claimed = {"bank": bank if 0 <= bank < TABLE_BANKS else 0, "table_length": length,
               "crc32": computed}
    if magic != MAGIC or sample_format != SAMPLE_FORMAT_INT16:
        raise TransferRejected(UploadStatus.BAD_HEADER, "unknown magic or sample format",
                               **claimed)
    if channels != TABLE_CHANNELS or not 0 <= bank < TABLE_BANKS or knot > KNOT_MAX_CODE:
        raise TransferRejected(UploadStatus.BAD_HEADER,
                               f"channels {channels}, bank {bank}, knot code {knot}", **claimed)
    if not (TABLE_MIN_LENGTH <= length <= TABLE_MAX_LENGTH and length & (length - 1) == 0):
        raise TransferRejected(UploadStatus.BAD_LENGTH, f"table length {length}", **claimed)
    if len(data) != TABLE_CHANNELS * length * 2:
        raise TransferRejected(
            UploadStatus.BAD_LENGTH, f"{len(data)} data bytes for length {length}", **claimed
        )
    if computed != crc:
        raise TransferRejected(
            UploadStatus.CRC_MISMATCH, f"CRC32 {computed:#010x}, header says {crc:#010x}",
            **claimed,
        )
    codes = np.frombuffer(data, dtype="<i2").astype(np.int16).reshape(TABLE_CHANNELS, length)
    return TableTransfer(bank=bank, codes=codes, crc32=crc, knot_code=knot)
