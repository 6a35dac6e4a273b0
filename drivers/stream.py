"""Host-side telemetry reassembly: wrapped wire samples -> unwrapped numpy batches.

The wire fields wrap (classic: sequence every 6.5 s, alpha every 256 cycles, counts every
2^24 counts). The unwrapper extends each field from the previous sample (nearest
representative), counts the samples missing between sequence numbers, and anchors on the
heartbeat (full alpha, position and board time) at the start and after any gap long
enough to make the nearest-representative rule ambiguous.

Loss is counted in telemetry blocks: classic CAN sends one sample from each block of
``TELEMETRY_CLASSIC_DECIMATION`` board samples, at a dithered offset inside the block, so
consecutive classic samples are 1..19 board samples apart and only the block number
(index // 10) says how many frames are missing. On CAN FD a block is one sample.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import numpy.typing as npt

from piezo_ilc.drivers.protocol.constants import (
    ALPHA_SCALE_RAD,
    CLASSIC_ALPHA_MODULUS,
    CLASSIC_COUNTS_MODULUS,
    CLASSIC_SEQUENCE_MODULUS,
    FD_ALPHA_MODULUS,
    FD_COUNTS_MODULUS,
    FD_SEQUENCE_MODULUS,
    SAMPLE_RATE_HZ,
    TELEMETRY_CLASSIC_DECIMATION,
)
from piezo_ilc.drivers.protocol.telemetry import RawTelemetry

# A gap longer than this (board clock, from the heartbeat) re-anchors on the heartbeat:
# well below the shortest wrap (classic sequence: 2^15 samples = 3.3 s).
REANCHOR_GAP_S = 1.0


@dataclass(frozen=True)
class TelemetryBatch:
    """Consecutive telemetry samples of one board, unwrapped.

    ``lost`` counts the samples detected missing before and within this batch (gaps in
    the telemetry block numbers, ``seq // block_size``); ``seq`` says exactly which board
    samples are present.
    """

    seq: npt.NDArray[np.int64]
    time_s: npt.NDArray[np.float64]
    alpha_rad: npt.NDArray[np.float64]
    counts: npt.NDArray[np.int64]
    lost: int

    @property
    def alpha(self) -> npt.NDArray[np.float64]:
        """Alias of ``alpha_rad`` (unwrapped commutation angle)."""
        return self.alpha_rad

    def __len__(self) -> int:
        return int(self.seq.size)


def _centered(x: npt.NDArray[np.int64], modulus: int) -> npt.NDArray[np.int64]:
    """x reduced into [-modulus/2, modulus/2)."""
    half = modulus // 2
    result: npt.NDArray[np.int64] = (x + half) % modulus - half
    return result


@dataclass
class _Anchor:
    seq: int
    alpha: int
    counts: int


class TelemetryUnwrapper:
    """Stateful unwrapping of one board's telemetry (classic or FD framing)."""

    def __init__(self, *, fd: bool) -> None:
        self.fd = fd
        self._seq_mod = FD_SEQUENCE_MODULUS if fd else CLASSIC_SEQUENCE_MODULUS
        self._alpha_mod = FD_ALPHA_MODULUS if fd else CLASSIC_ALPHA_MODULUS
        self._counts_mod = FD_COUNTS_MODULUS if fd else CLASSIC_COUNTS_MODULUS
        # board samples per telemetry block: each block yields one sample (or, on FD, is one)
        self.block_size = 1 if fd else TELEMETRY_CLASSIC_DECIMATION
        self._last: _Anchor | None = None
        self._status: _Anchor | None = None
        # sequence of the last sample before a re-anchor on the heartbeat: the gap up to
        # the next sample still counts as lost (None after a restart: nothing to compare)
        self._seq_before_gap: int | None = None
        self.resyncs = 0
        # classic samples discarded for want of a heartbeat anchor (see feed)
        self.unanchored = 0

    def note_status(self, board_time_s: float, alpha_rad: float, counts: int) -> None:
        """Record the latest heartbeat (full-range values) as an anchor."""
        self._status = _Anchor(
            round(board_time_s * SAMPLE_RATE_HZ), round(alpha_rad / ALPHA_SCALE_RAD), counts
        )
        if self._last is not None and (
            self._status.seq - self._last.seq > REANCHOR_GAP_S * SAMPLE_RATE_HZ
        ):
            # long silence: the previous sample is no longer a safe anchor
            self._seq_before_gap = self._last.seq
            self._last = None

    def reset(self) -> None:
        """Forget all history (the board restarted)."""
        self._last = None
        self._status = None
        self._seq_before_gap = None

    def _reference(self, raw: RawTelemetry, index: int) -> _Anchor | None:
        if self._status is not None:
            return self._status
        if not self.fd:
            # The 16-bit classic sequence gives the board index only modulo 2^16, which is
            # not a multiple of the block size: without the heartbeat's board time neither
            # a sample's time nor its block (the loss count) is known, so it is not used.
            return None
        return _Anchor(int(raw.sequence[index]), int(raw.alpha[index]), int(raw.counts[index]))

    def feed(self, raw: RawTelemetry) -> TelemetryBatch | None:
        """Unwrap a decoded run of samples (arrival order); None when it holds no sample."""
        n = len(raw)
        if n == 0:
            return None
        seq = np.empty(n, dtype=np.int64)
        alpha = np.empty(n, dtype=np.int64)
        counts = np.empty(n, dtype=np.int64)
        lost = 0
        start = 0
        while start < n:
            previous = self._last
            fresh = previous is None
            reference = self._reference(raw, start) if previous is None else previous
            if reference is None:
                self.unanchored += n - start
                n = start  # the rest waits for a heartbeat (at most one heartbeat period)
                break
            d_seq = _centered(
                np.diff(raw.sequence[start:], prepend=reference.seq), self._seq_mod
            )
            d_alpha = _centered(np.diff(raw.alpha[start:], prepend=reference.alpha),
                                self._alpha_mod)
            d_counts = _centered(np.diff(raw.counts[start:], prepend=reference.counts),
                                 self._counts_mod)
            # a sequence that does not advance means the board restarted or a frame repeated:
            # stop this segment there and re-anchor
            backwards = np.flatnonzero(d_seq[1:] <= 0) + 1 if d_seq.size > 1 else np.zeros(0)
            if not fresh and d_seq[0] <= 0:
                self._last = None
                self._seq_before_gap = None
                self.resyncs += 1
                continue
            end = n if backwards.size == 0 else start + int(backwards[0])
            length = end - start
            seq[start:end] = reference.seq + np.cumsum(d_seq[:length])
            alpha[start:end] = reference.alpha + np.cumsum(d_alpha[:length])
            counts[start:end] = reference.counts + np.cumsum(d_counts[:length])
            # one sample per block: the missing frames are the block numbers skipped
            blocks = seq[start:end] // self.block_size
            if not fresh:
                blocks = np.concatenate(([reference.seq // self.block_size], blocks))
            lost += int(np.sum(np.maximum(np.diff(blocks) - 1, 0)))
            if fresh and self._seq_before_gap is not None:
                gap = int(blocks[0]) - self._seq_before_gap // self.block_size
                lost += max(gap - 1, 0)
            self._seq_before_gap = None
            self._last = _Anchor(int(seq[end - 1]), int(alpha[end - 1]), int(counts[end - 1]))
            if end < n:
                self._last = None
                self._seq_before_gap = None
                self._status = None  # the heartbeat anchor predates the restart
                self.resyncs += 1
            start = end
        if n == 0:
            return None
        seq, alpha, counts = seq[:n], alpha[:n], counts[:n]
        return TelemetryBatch(
            seq=seq,
            time_s=seq.astype(np.float64) / SAMPLE_RATE_HZ,
            alpha_rad=alpha.astype(np.float64) * ALPHA_SCALE_RAD,
            counts=counts,
            lost=lost,
        )
