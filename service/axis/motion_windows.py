"""Operation windows: whole cycles of real motion, cut from the telemetry, to learn from.

Pure and synchronous. Every stretch of motion in one direction is a candidate, whatever
its speed profile (accelerations, the brake of a move): once α has walked the window's
whole number of cycles, the window is handed out. A reversal starts a new stretch at the
turning point; a batch slower than ``MIN_WALKING_HZ`` (a hold, the end of a landing) or
a stretch that stays short of a window for ``MAX_STRETCH_S`` is dropped. After a window
is handed out the cutter waits (``resume``): learning from that window may change the
tables, so the next window starts with the first sample fed after the new tables took
over (or after the verdict, when they did not change).
"""

from __future__ import annotations

import numpy as np
import numpy.typing as npt

from piezo_ilc.service.axis.window import FIRST_SAMPLE, TWO_PI, TrialData, TrialRecorder

# A stretch that has not covered its window in this long is no walking (a hold, a
# creep): drop it, so a long hold keeps no samples.
MAX_STRETCH_S = 30.0
# α steps at most this large are standing still (TrialRecorder's own tolerance).
STILL_RAD = 1e-9
# A batch walked slower than this (on average) is no walking: a hold's corrections, the
# last of a landing. It ends the stretch, so a window never holds a pile of samples at
# one angle, nor two moves with a hold between them.
MIN_WALKING_HZ = 0.05


class MotionWindows:
    """Hands out windows of ``cycles`` whole cycles walked in one direction by one table.

    Parameters
    ----------
    cycles : int
        Whole cycles per window.
    block_size : int
        Board samples per telemetry block (``TrialRecorder``'s loss accounting).
    """

    def __init__(self, cycles: int, block_size: int = 1) -> None:
        if cycles < 1:
            raise ValueError(f"cycles must be >= 1, got {cycles}")
        self.cycles = cycles
        self.block_size = block_size
        self._recorder: TrialRecorder | None = None
        self._direction = 0  # of the stretch under way (0: none yet)
        self._stretch_started = 0.0
        self._last_alpha: float | None = None
        self._waiting = False
        self.windows = 0  # handed out so far

    @property
    def waiting(self) -> bool:
        """A window was handed out; nothing is collected until ``resume``."""
        return self._waiting

    def resume(self) -> None:
        """Collect again, from the next sample fed."""
        self._waiting = False
        self.discard()

    def discard(self) -> None:
        """Forget the stretch under way (its motion was interrupted, or its table left)."""
        self._recorder = None
        self._direction = 0
        self._last_alpha = None

    def feed(
        self,
        time_s: npt.NDArray[np.float64],
        alpha: npt.NDArray[np.float64],
        counts: npt.NDArray[np.int64],
        seq: npt.NDArray[np.int64],
    ) -> TrialData | None:
        """One telemetry batch; the window it completed, if any (then ``waiting``)."""
        if self._waiting or alpha.size == 0:
            return None
        previous = float(alpha[0]) if self._last_alpha is None else self._last_alpha
        self._last_alpha = float(alpha[-1])
        if alpha.size > 1 and time_s[-1] > time_s[0]:
            speed = abs(float(alpha[-1]) - previous) / (TWO_PI * float(time_s[-1] - time_s[0]))
            if speed < MIN_WALKING_HZ:
                self._recorder, self._direction = None, 0
                return None
        steps = np.diff(np.concatenate(([previous], alpha)))
        signs = np.where(np.abs(steps) > STILL_RAD, np.sign(steps), 0.0).astype(np.int64)
        start = 0
        while start < alpha.size:
            if self._direction == 0:
                moving = np.flatnonzero(signs[start:])
                if moving.size == 0:
                    return None  # standing still
                first = start + int(moving[0])
                self._begin(int(signs[first]), float(time_s[first]))
                start = max(first - 1, start)  # the stretch starts where the motion did
            against = np.flatnonzero(signs[start:] == -self._direction)
            end = alpha.size if against.size == 0 else start + int(against[0])
            window = self._take(time_s[start:end], alpha[start:end], counts[start:end],
                                seq[start:end])
            if window is not None or end == alpha.size:
                return window
            # the motion turned between end - 1 and end: a new stretch from the turn
            self._recorder, self._direction = None, 0
            start = end - 1
            signs[start] = 0
        return None

    def _begin(self, direction: int, time_s: float) -> None:
        self._direction = direction
        self._stretch_started = time_s
        self._recorder = TrialRecorder(self.cycles, self.block_size, FIRST_SAMPLE, direction)

    def _take(
        self,
        time_s: npt.NDArray[np.float64],
        alpha: npt.NDArray[np.float64],
        counts: npt.NDArray[np.int64],
        seq: npt.NDArray[np.int64],
    ) -> TrialData | None:
        recorder = self._recorder
        if recorder is None or alpha.size == 0:
            return None
        if recorder.feed(time_s, alpha, counts, seq):
            self._waiting = True
            self.windows += 1
            window = recorder.result()
            self._recorder, self._direction = None, 0
            return window
        if float(time_s[-1]) - self._stretch_started > MAX_STRETCH_S:
            self._recorder, self._direction = None, 0
        return None
