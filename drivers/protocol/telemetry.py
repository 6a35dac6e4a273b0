"""Numpy batch codec of the telemetry frames (checked bit for bit against cantools).

Classic CAN (``TELEMETRY``, 8 bytes, one board sample from each block of 10)::

    bits 0..15   sequence        board sample index mod 2^16
    bits 16..39  alpha           alpha mod 256 cycles, 2^16 units per cycle
    bits 40..63  position_counts low 24 bits of the encoder position (signed)

CAN FD (``TELEMETRY_FD``, 64 bytes, up to 7 consecutive board samples)::

    bytes 0..3   sequence of sample 0 (mod 2^32)
    byte  4      sample_count (1..7)
    byte  5      slot_valid: bit i set when slot i carries a sample (the low sample_count
                 bits), so a tool reading the DBC can tell an unused (zero) slot apart
    bytes 6..7   reserved (0)
    bytes 8+8i   alpha_i (uint32, mod 65536 cycles), position_counts_i (int32)

The fields wrap; the host unwraps them (``drivers.stream``), anchored by the heartbeat.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np
import numpy.typing as npt

from piezo_ilc.drivers.protocol.constants import (
    CLASSIC_ALPHA_MODULUS,
    CLASSIC_COUNTS_MODULUS,
    CLASSIC_SEQUENCE_MODULUS,
    FD_ALPHA_MODULUS,
    FD_SEQUENCE_MODULUS,
    TELEMETRY_FD_SAMPLES,
)

CLASSIC_FRAME_BYTES = 8
FD_FRAME_BYTES = 64

FD_DTYPE = np.dtype(
    [
        ("sequence", "<u4"),
        ("sample_count", "u1"),
        ("slot_valid", "u1"),
        ("reserved", "V2"),
        ("samples", [("alpha", "<u4"), ("counts", "<i4")], (TELEMETRY_FD_SAMPLES,)),
    ]
)
assert FD_DTYPE.itemsize == FD_FRAME_BYTES


@dataclass(frozen=True)
class RawTelemetry:
    """Samples as they are on the wire (wrapped), in arrival order, plus the reject count."""

    sequence: npt.NDArray[np.int64]
    alpha: npt.NDArray[np.int64]
    counts: npt.NDArray[np.int64]
    malformed: int

    def __len__(self) -> int:
        return int(self.sequence.size)


_EMPTY = np.zeros(0, dtype=np.int64)


def _join(frames: Sequence[bytes | bytearray], size: int) -> tuple[bytes, int]:
    """The frames of exactly ``size`` bytes concatenated, and how many were not."""
    data = b"".join(frames)
    if len(data) == size * len(frames) and all(len(f) == size for f in frames):
        return data, 0
    good = [bytes(f) for f in frames if len(f) == size]
    return b"".join(good), len(frames) - len(good)


def decode_classic(frames: Sequence[bytes | bytearray]) -> RawTelemetry:
    """Decode classic telemetry frames; frames of the wrong length are counted and dropped."""
    data, malformed = _join(frames, CLASSIC_FRAME_BYTES)
    if not data:
        return RawTelemetry(_EMPTY, _EMPTY, _EMPTY, malformed)
    words = np.frombuffer(data, dtype="<u8")
    sequence = (words & np.uint64(0xFFFF)).astype(np.int64)
    alpha = ((words >> np.uint64(16)) & np.uint64(0xFFFFFF)).astype(np.int64)
    counts = ((words >> np.uint64(40)) & np.uint64(0xFFFFFF)).astype(np.int64)
    counts -= (counts & 0x800000) << 1  # sign-extend the 24-bit field
    return RawTelemetry(sequence, alpha, counts, malformed)


def decode_fd(frames: Sequence[bytes | bytearray]) -> RawTelemetry:
    """Decode CAN FD telemetry frames into one flat array of samples.

    Frames of the wrong length, with a sample count outside 1..7 or slot-valid bits that
    disagree with it are counted and dropped.
    """
    data, malformed = _join(frames, FD_FRAME_BYTES)
    if not data:
        return RawTelemetry(_EMPTY, _EMPTY, _EMPTY, malformed)
    records = np.frombuffer(data, dtype=FD_DTYPE)
    count = records["sample_count"].astype(np.int64)
    valid = (count >= 1) & (count <= TELEMETRY_FD_SAMPLES) & (
        records["slot_valid"].astype(np.int64) == (1 << np.clip(count, 0, 8)) - 1)
    malformed += int(np.count_nonzero(~valid))
    records, count = records[valid], count[valid]
    index = np.arange(TELEMETRY_FD_SAMPLES, dtype=np.int64)
    mask = index[None, :] < count[:, None]
    first = records["sequence"].astype(np.int64)
    sequence = (first[:, None] + index[None, :]) % FD_SEQUENCE_MODULUS
    alpha = records["samples"]["alpha"].astype(np.int64)
    counts = records["samples"]["counts"].astype(np.int64)
    return RawTelemetry(sequence[mask], alpha[mask], counts[mask], malformed)


def encode_classic(
    sequence: npt.NDArray[np.int64], alpha: npt.NDArray[np.int64], counts: npt.NDArray[np.int64]
) -> list[bytes]:
    """One classic frame per sample; every field is reduced modulo its wire range."""
    words = (
        (sequence.astype(np.uint64) % np.uint64(CLASSIC_SEQUENCE_MODULUS))
        | ((alpha % CLASSIC_ALPHA_MODULUS).astype(np.uint64) << np.uint64(16))
        | ((counts % CLASSIC_COUNTS_MODULUS).astype(np.uint64) << np.uint64(40))
    )
    data = words.astype("<u8").tobytes()
    return [data[i : i + CLASSIC_FRAME_BYTES] for i in range(0, len(data), CLASSIC_FRAME_BYTES)]


def encode_fd(
    first_sequence: int, alpha: npt.NDArray[np.int64], counts: npt.NDArray[np.int64]
) -> list[bytes]:
    """Consecutive samples from ``first_sequence`` packed 7 per 64-byte frame."""
    n = int(alpha.size)
    frame_count = -(-n // TELEMETRY_FD_SAMPLES)
    records = np.zeros(frame_count, dtype=FD_DTYPE)
    starts = np.arange(frame_count, dtype=np.int64) * TELEMETRY_FD_SAMPLES
    records["sequence"] = ((first_sequence + starts) % FD_SEQUENCE_MODULUS).astype(np.uint32)
    sample_count = np.minimum(TELEMETRY_FD_SAMPLES, n - starts)
    records["sample_count"] = sample_count.astype(np.uint8)
    records["slot_valid"] = ((1 << sample_count) - 1).astype(np.uint8)
    padded = frame_count * TELEMETRY_FD_SAMPLES
    alpha_padded = np.zeros(padded, dtype=np.int64)
    alpha_padded[:n] = alpha % FD_ALPHA_MODULUS
    # int32 two's complement of the low 32 bits
    counts_padded = np.zeros(padded, dtype=np.int64)
    counts_padded[:n] = counts
    records["samples"]["alpha"] = alpha_padded.astype(np.uint32).reshape(frame_count, -1)
    records["samples"]["counts"] = (
        counts_padded.astype(np.uint64).astype(np.uint32).view(np.int32).reshape(frame_count, -1)
    )
    data = records.tobytes()
    return [data[i : i + FD_FRAME_BYTES] for i in range(0, len(data), FD_FRAME_BYTES)]
