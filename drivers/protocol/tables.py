"""Table transfer format: the ISO-TP payload that carries one bank of waveform tables.

Layout (little-endian)::

    offset  size  field
    0       4     magic b"PZTB"
    4       1     format version (1)
    5       1     channels (4: c1 c2 s1 s2)
    6       1     bank (0 or 1)
    7       1     sample format (0: int16 DAC codes)
    8       2     table length L (entries per channel, power of two 256..4096)
    10      2     reserved (0)
    12      4     CRC32 (zlib.crc32) of the data bytes
    16      8·L   data: channel-major int16 little-endian, c1[0..L), c2, s1, s2
"""

from __future__ import annotations

import struct
import zlib
from dataclasses import dataclass

import numpy as np
import numpy.typing as npt

from piezo_ilc.drivers.protocol.constants import (
    TABLE_BANKS,
    TABLE_CHANNELS,
    TABLE_MAX_LENGTH,
    TABLE_MIN_LENGTH,
    UploadStatus,
)
from piezo_ilc.drivers.protocol.errors import ProtocolError

MAGIC = b"PZTB"
FORMAT_VERSION = 1
SAMPLE_FORMAT_INT16 = 0
HEADER = struct.Struct("<4sBBBBHHI")
HEADER_SIZE = HEADER.size  # 16


class TransferRejected(ProtocolError):
    """A received transfer fails validation; ``status`` is the board's answer."""

    def __init__(self, status: UploadStatus, message: str) -> None:
        self.status = status
        super().__init__(message)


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
    """One decoded and verified transfer: the bank and its (4, L) int16 codes."""

    bank: int
    codes: npt.NDArray[np.int16]
    crc32: int

    @property
    def table_length(self) -> int:
        return int(self.codes.shape[1])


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


def encode_transfer(codes: npt.NDArray[np.int16], bank: int) -> bytes:
    """The ISO-TP payload for uploading ``codes`` into ``bank``."""
    checked = validate_codes(codes)
    if not 0 <= bank < TABLE_BANKS:
        raise ProtocolError(f"bank {bank} outside 0..{TABLE_BANKS - 1}")
    data = checked.astype("<i2").tobytes()
    header = HEADER.pack(
        MAGIC, FORMAT_VERSION, TABLE_CHANNELS, bank, SAMPLE_FORMAT_INT16, checked.shape[1], 0,
        zlib.crc32(data) & 0xFFFFFFFF,
    )
    return header + data


def peek_bank(payload: bytes | bytearray) -> int | None:
    """The bank a payload claims, or None when even the header is unreadable."""
    if len(payload) < HEADER_SIZE or payload[:4] != MAGIC:
        return None
    return int(payload[6])


def decode_transfer(payload: bytes | bytearray) -> TableTransfer:
    """Validate a received payload (header, length, CRC) and return its tables.

    Raises
    ------
    TransferRejected
        With the status the board answers: BAD_HEADER, BAD_LENGTH or CRC_MISMATCH.
    """
    if len(payload) < HEADER_SIZE:
        raise TransferRejected(UploadStatus.BAD_HEADER, f"{len(payload)}-byte transfer")
    magic, version, channels, bank, sample_format, length, _reserved, crc = HEADER.unpack_from(
        payload
    )
    if magic != MAGIC or version != FORMAT_VERSION or sample_format != SAMPLE_FORMAT_INT16:
        raise TransferRejected(UploadStatus.BAD_HEADER, "unknown magic, version or format")
    if channels != TABLE_CHANNELS or not 0 <= bank < TABLE_BANKS:
        raise TransferRejected(UploadStatus.BAD_HEADER, f"channels {channels}, bank {bank}")
    if not (TABLE_MIN_LENGTH <= length <= TABLE_MAX_LENGTH and length & (length - 1) == 0):
        raise TransferRejected(UploadStatus.BAD_LENGTH, f"table length {length}")
    data = bytes(payload[HEADER_SIZE:])
    if len(data) != TABLE_CHANNELS * length * 2:
        raise TransferRejected(
            UploadStatus.BAD_LENGTH, f"{len(data)} data bytes for length {length}"
        )
    actual = zlib.crc32(data) & 0xFFFFFFFF
    if actual != crc:
        raise TransferRejected(
            UploadStatus.CRC_MISMATCH, f"CRC32 {actual:#010x}, header says {crc:#010x}"
        )
    codes = np.frombuffer(data, dtype="<i2").astype(np.int16).reshape(TABLE_CHANNELS, length)
    return TableTransfer(bank=bank, codes=codes, crc32=crc)
