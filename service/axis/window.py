"""Cut one trial out of the telemetry stream: a window of whole cycles.

Pure and synchronous (no board, no asyncio), so the windowing is tested on its own. The
axis feeds every telemetry batch it receives after starting the motion; the recorder
drops what comes before the window's start (by default the first multiple of 2π; any α
the caller names, such as where new tables took over, or the first sample), keeps samples
until alpha has advanced by the planned number of whole cycles, and counts the samples
lost inside the window. A window walks forward (alpha rising) or backward.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
import numpy.typing as npt

from piezo_ilc.service.errors import TrialDataError

TWO_PI = 2.0 * math.pi
FIRST_SAMPLE = -math.inf  # start_alpha: the first sample (the last one standing, if any)


@dataclass(frozen=True)
class TrialData:
    """Samples of one finished trial window."""

    time_s: npt.NDArray[np.float64]
    alpha: npt.NDArray[np.float64]  # unwrapped, from the starting cycle boundary
    counts: npt.NDArray[np.int64]
    start_alpha: float  # where the window started [rad] (a boundary, a switch, a sample)
    cycles: int
    samples_lost: int
    direction: int = 1  # +1: alpha rising, -1: falling

    @property
    def alpha_span_rad(self) -> float:
        """|α covered| by the samples [rad]."""
        return abs(float(self.alpha[-1] - self.alpha[0])) if self.alpha.size else 0.0

    @property
    def samples_received(self) -> int:
        return int(self.alpha.size)

    @property
    def duration_s(self) -> float:
        """Board time from the first to the last sample [s]."""
        return float(self.time_s[-1] - self.time_s[0]) if self.time_s.size > 1 else 0.0

    def position(self, metres_per_count: float) -> npt.NDArray[np.float64]:
        """Encoder position [m] (absolute; the learner takes it relative to the start)."""
        return self.counts.astype(np.float64) * metres_per_count


class TrialRecorder:
    """Accumulates telemetry until a trial window of ``cycles`` whole cycles is complete.

    Parameters
    ----------
    cycles : int
        Whole step cycles the trial covers.
    block_size : int
        Board samples per telemetry block, each of which yields one telemetry sample: 1 for
        CAN FD, the decimation (10) for classic CAN, which sends one sample per block at a
        dithered offset, so a sample's block is ``seq // block_size`` and the gaps between
        sequence numbers (1..19 board samples) say nothing by themselves.
    start_alpha : float, optional
        The window starts at the first sample at or beyond this α [rad] in the direction
        of travel (``FIRST_SAMPLE``, an infinity: at the first sample, or, when the mover
        stands, at the last sample before it moves); None: at the first multiple of 2π.
    direction : {1, -1}
        1: alpha rises through the window; -1: it falls.
    lead_in_rad : float, optional
        Walk this far past ``start_alpha`` (with ``FIRST_SAMPLE``: past where the mover
        stood) before the window starts: a lead-in, so that the window does not hold the
        transient of starting or of new tables. Not with ``start_alpha`` None.
    not_before_s : float, optional
        Board time before which no sample is in the window: where the trial's step
        frequency takes effect on the board (its motion is queued ahead, protocol v3).
        A start angle already passed by then moves to a lead-in after it.
    """

    def __init__(
        self,
        cycles: int,
        block_size: int = 1,
        start_alpha: float | None = None,
        direction: int = 1,
        lead_in_rad: float = 0.0,
        not_before_s: float = -math.inf,
    ) -> None:
        if cycles < 1:
            raise ValueError(f"cycles must be >= 1, got {cycles}")
        if block_size < 1:
            raise ValueError(f"block_size must be >= 1, got {block_size}")
        if direction not in (1, -1):
            raise ValueError(f"direction must be 1 or -1, got {direction}")
        if start_alpha is not None and math.isnan(start_alpha):
            raise ValueError("start_alpha must not be NaN")
        if not (math.isfinite(lead_in_rad) and lead_in_rad >= 0.0):
            raise ValueError(f"lead_in_rad must be finite and >= 0, got {lead_in_rad}")
        if start_alpha is None and lead_in_rad > 0.0:
            raise ValueError("a lead-in needs a start_alpha (or FIRST_SAMPLE)")
        if start_alpha is not None and math.isfinite(start_alpha):
            start_alpha += direction * lead_in_rad
        if math.isnan(not_before_s):
            raise ValueError("not_before_s must not be NaN")
        self.lead_in_rad = lead_in_rad
        self.not_before_s = not_before_s
        self.cycles = cycles
        self.block_size = block_size
        self.direction = direction
        self._start_alpha: float | None = None
        self._boundary: float | None = start_alpha
        self._rest_alpha: float | None = None  # FIRST_SAMPLE: where the mover stood
        self._end_alpha: float | None = None
        self._chunks: list[tuple[npt.NDArray[np.float64], ...]] = []
        self._counts: list[npt.NDArray[np.int64]] = []
        self._lost = 0
        self._last_alpha = -math.inf
        self._last_block: int | None = None
        self.done = False

    @property
    def started(self) -> bool:
        return self._start_alpha is not None

    @property
    def start_alpha(self) -> float | None:
        return self._start_alpha

    @property
    def end_alpha(self) -> float | None:
        """α [rad] where the window ends, once started."""
        return self._end_alpha

    @property
    def first_time_s(self) -> float | None:
        """Board time of the window's first sample, once started."""
        return float(self._chunks[0][0][0]) if self._chunks else None

    @property
    def origin(self) -> tuple[float, int] | None:
        """(alpha [rad], encoder counts) of the window's first sample, once started."""
        if not self._chunks:
            return None
        return float(self._chunks[0][1][0]), int(self._counts[0][0])

    def progress(self) -> float:
        """Fraction of the trial's alpha range covered so far, 0..1."""
        if self._start_alpha is None or self._end_alpha is None or not self._chunks:
            return 0.0
        span = abs(self._end_alpha - self._start_alpha)
        covered = abs(float(self._chunks[-1][1][-1]) - self._start_alpha)
        return min(1.0, max(0.0, covered / span))

    def feed(
        self,
        time_s: npt.ArrayLike,
        alpha: npt.ArrayLike,
        counts: npt.ArrayLike,
        seq: npt.ArrayLike | None = None,
        lost: int = 0,
    ) -> bool:
        """Add one batch; True once the window is complete.

        With ``seq`` (unwrapped board sample indices) the samples lost inside the window
        are counted exactly from the gaps in the block numbers; without it, ``lost``
        (samples missing before this batch) is added for batches inside the window.
        """
        if self.done:
            return True
        t = np.asarray(time_s, dtype=np.float64)
        a = np.asarray(alpha, dtype=np.float64)
        c = np.asarray(counts, dtype=np.int64)
        q = None if seq is None else np.asarray(seq, dtype=np.int64)
        if q is not None and q.shape != a.shape:
            raise TrialDataError(f"seq shape {q.shape} differs from alpha {a.shape}")
        if not (t.shape == a.shape == c.shape) or a.ndim != 1:
            raise TrialDataError(f"batch arrays differ in shape: {t.shape}, {a.shape}, {c.shape}")
        if a.size == 0:
            return False
        if not (np.all(np.isfinite(a)) and np.all(np.isfinite(t))):
            raise TrialDataError("telemetry batch holds non-finite alpha or time")
        d = self.direction
        if self._start_alpha is None and t[-1] < self.not_before_s:
            return False  # the trial's f is not on the board yet (it may walk the other way)
        trimmed = False
        if self._start_alpha is None and t[0] < self.not_before_s:
            keep = int(np.searchsorted(t, self.not_before_s))
            t, a, c = t[keep:], a[keep:], c[keep:]
            q = None if q is None else q[keep:]
            trimmed = True
        walked = d * a  # rising through the window, whichever way the mover walks
        if walked[0] < self._last_alpha - 1e-9 or np.any(np.diff(walked) < -1e-9):
            raise TrialDataError("alpha ran backwards inside a trial (unwrapped alpha expected)")
        self._last_alpha = float(walked[-1])
        if trimmed:
            boundary = self._boundary
            if boundary is not None and math.isfinite(boundary) and walked[0] > d * boundary:
                # the start angle passed before the f took effect: a lead-in from there
                self._boundary = float(a[0]) + d * self.lead_in_rad
        if self._start_alpha is None:
            if self._boundary is None:
                # The first multiple of 2π at or beyond the first sample seen; fixed once,
                # since the crossing may fall between two batches.
                self._boundary = d * TWO_PI * math.ceil(float(walked[0]) / TWO_PI - 1e-9)
            boundary = self._boundary
            if math.isinf(boundary) and self.lead_in_rad > 0.0:
                # FIRST_SAMPLE with a lead-in: from where the mover stood, that much further
                self._rest_alpha = float(a[0])
                self._boundary = boundary = self._rest_alpha + d * self.lead_in_rad
            if math.isinf(boundary):
                # FIRST_SAMPLE: from the last sample standing before the motion
                if self._rest_alpha is None:
                    self._rest_alpha = float(a[0])
                moved = np.flatnonzero(np.abs(a - self._rest_alpha) > 1e-9)
                inside = moved[:1] - (1 if moved.size and moved[0] > 0 else 0)
            else:
                inside = np.nonzero(walked >= d * boundary)[0]
            if inside.size == 0:
                return False  # still before the window's start
            first = int(inside[0])
            start = boundary if math.isfinite(boundary) else float(a[first])
            self._start_alpha = start
            self._end_alpha = start + d * TWO_PI * self.cycles
            t, a, c, walked = t[first:], a[first:], c[first:], walked[first:]
            q = None if q is None else q[first:]
            lost = 0  # losses before the start are not the trial's
        assert self._end_alpha is not None
        end = int(np.searchsorted(walked, d * self._end_alpha, side="right"))
        if end < a.size:
            self.done = True
        t, a, c = t[:end], a[:end], c[:end]
        if q is not None:
            q = q[:end]
            if q.size:
                blocks = q // self.block_size
                # the window's first sample has no predecessor inside the window
                previous = blocks[0] - 1 if self._last_block is None else self._last_block
                gaps = np.diff(np.concatenate(([previous], blocks))) - 1
                if np.any(gaps < 0):
                    raise TrialDataError(
                        "telemetry sequence numbers ran backwards (or repeated a block)")
                self._lost += int(gaps.sum())
                self._last_block = int(blocks[-1])
        else:
            self._lost += int(max(lost, 0))
        if a.size:
            self._chunks.append((t, a))
            self._counts.append(c)
        return self.done

    def result(self) -> TrialData:
        """The finished window (call once ``feed`` returned True)."""
        if not self.done or self._start_alpha is None:
            raise TrialDataError("the trial window is not complete yet")
        if self._chunks:
            time_s = np.concatenate([ch[0] for ch in self._chunks])
            alpha = np.concatenate([ch[1] for ch in self._chunks])
            counts = np.concatenate(self._counts)
        else:
            time_s = np.empty(0)
            alpha = np.empty(0)
            counts = np.empty(0, dtype=np.int64)
        return TrialData(
            time_s=time_s,
            alpha=alpha,
            counts=counts,
            start_alpha=self._start_alpha,
            cycles=self.cycles,
            samples_lost=self._lost,
            direction=self.direction,
        )
