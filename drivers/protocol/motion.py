"""The board's motion queue as a pure model: timed segments of f_alpha, linear in time.

Host and board share this rule (PROTOCOL.md, "Motion queue"): the board executes its queue
with it, the host keeps a mirror of what it queued to know where the board will be. A
segment is (start tick, duration, end f); its start f is what the plan runs at its start
tick, so the plan is continuous in f. A segment that starts before the queue's end replaces
the queue from its start on (the segment running there is cut); one that starts at or after
the end appends (a gap at f = 0 is a wait; a gap at f != 0 is an underrun when the board
reaches it).

Time is the board's sample clock in ticks (``SAMPLE_RATE_HZ``); a sample k runs at the
plan's f at k + 1/2, so the α it integrates over a linear segment is the exact integral.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
import numpy.typing as npt

from piezo_ilc.drivers.protocol.constants import (
    SAMPLE_RATE_HZ,
    SEGMENT_MAX_TICKS,
    SEGMENT_QUEUE_CAPACITY,
    SEGMENT_START_MODULUS,
    SegmentRefusal,
)

FloatArray = npt.NDArray[np.float64]


@dataclass(frozen=True)
class PlannedSegment:
    """f_alpha from ``start_hz`` to ``end_hz``, linear over [start_tick, start_tick + duration)."""

    start_tick: int
    duration_ticks: int
    start_hz: float
    end_hz: float

    @property
    def end_tick(self) -> int:
        return self.start_tick + self.duration_ticks

    def frequency_at(self, tick: float) -> float:
        """f [Hz] at ``tick`` (clipped to the segment)."""
        u = min(max((tick - self.start_tick) / self.duration_ticks, 0.0), 1.0)
        return self.start_hz + (self.end_hz - self.start_hz) * u

    def cycles_between(self, a: float, b: float) -> float:
        """Cycles walked over [a, b) ∩ the segment (exact for the linear f)."""
        lo, hi = max(a, self.start_tick), min(b, self.end_tick)
        if hi <= lo:
            return 0.0
        return 0.5 * (self.frequency_at(lo) + self.frequency_at(hi)) * (hi - lo) / SAMPLE_RATE_HZ

    def cut(self, tick: int) -> PlannedSegment:
        """This segment ending at ``tick`` (start < tick < end), with its f there."""
        return PlannedSegment(self.start_tick, tick - self.start_tick, self.start_hz,
                              self.frequency_at(tick))


def unwrap_start(start_mod: int, now_tick: int) -> int:
    """The absolute tick nearest ``now_tick`` whose value modulo 2^24 is ``start_mod``."""
    half = SEGMENT_START_MODULUS // 2
    return now_tick + ((start_mod - now_tick + half) % SEGMENT_START_MODULUS) - half


def ramp_ticks(from_hz: float, rate_hz_per_s: float) -> int:
    """Ticks a controlled stop from ``from_hz`` takes at ``rate_hz_per_s`` (0: at once)."""
    if rate_hz_per_s <= 0.0 or from_hz == 0.0:
        return 0
    return max(1, math.ceil(abs(from_hz) / rate_hz_per_s * SAMPLE_RATE_HZ))


class MotionPlan:
    """The queue: segments in time order, at most ``capacity`` of them."""

    def __init__(self, capacity: int = SEGMENT_QUEUE_CAPACITY) -> None:
        self.capacity = capacity
        self.segments: list[PlannedSegment] = []
        self.resting_hz = 0.0  # f before the first segment (the board's f when it queued)

    @property
    def end_tick(self) -> int | None:
        return self.segments[-1].end_tick if self.segments else None

    @property
    def end_hz(self) -> float:
        return self.segments[-1].end_hz if self.segments else self.resting_hz

    def __len__(self) -> int:
        return len(self.segments)

    def frequency_at(self, tick: float) -> float:
        """The plan's f at ``tick``: the segment's there, else the last end f before it."""
        f = self.resting_hz
        for segment in self.segments:
            if tick < segment.start_tick:
                return f
            if tick < segment.end_tick:
                return segment.frequency_at(tick)
            f = segment.end_hz
        return f

    def insert(self, start_tick: int, duration_ticks: int, end_hz: float,
               now_tick: int) -> SegmentRefusal:
        """Queue one segment (absolute ticks); SegmentRefusal.NONE when it is queued."""
        if start_tick < now_tick:
            return SegmentRefusal.LATE
        kept: list[PlannedSegment] = []
        for segment in self.segments:
            if segment.start_tick >= start_tick:
                break
            kept.append(segment.cut(start_tick) if segment.end_tick > start_tick else segment)
        if len(kept) >= self.capacity:
            return SegmentRefusal.QUEUE_FULL
        # kept empty: nothing of the queue runs before the start, so f there is the resting f
        start_hz = kept[-1].end_hz if kept else self.resting_hz
        kept.append(PlannedSegment(start_tick, duration_ticks, start_hz, end_hz))
        self.segments = kept
        return SegmentRefusal.NONE

    def stop_at(self, tick: int, deceleration_hz_per_s: float) -> None:
        """Replace the queue from ``tick`` on with a ramp to f = 0 (a controlled stop)."""
        f = self.frequency_at(tick)
        kept = [s.cut(tick) if s.end_tick > tick else s for s in self.segments
                if s.start_tick < tick]
        ticks = ramp_ticks(f, deceleration_hz_per_s)
        while ticks > 0:
            step = min(ticks, SEGMENT_MAX_TICKS)
            end = f * (ticks - step) / ticks
            kept.append(PlannedSegment(tick, step, f, end))
            tick, f, ticks = tick + step, end, ticks - step
        self.segments = kept
        if not kept:
            self.resting_hz = 0.0

    def clear(self) -> None:
        self.segments = []
        self.resting_hz = 0.0

    def drop_done(self, tick: int) -> None:
        """Forget the segments that ended at or before ``tick``."""
        done = [s for s in self.segments if s.end_tick <= tick]
        if done:
            self.resting_hz = done[-1].end_hz
            self.segments = [s for s in self.segments if s.end_tick > tick]

    def remaining_cycles(self, tick: float) -> float:
        """Cycles the plan still walks from ``tick`` to its end."""
        end = self.end_tick
        if end is None:
            return 0.0
        return sum(s.cycles_between(tick, end) for s in self.segments)

    def cycles_between(self, a: float, b: float) -> float:
        return sum(s.cycles_between(a, b) for s in self.segments)

    def frequencies(self, first_tick: int, count: int) -> FloatArray:
        """f [Hz] of samples first_tick .. first_tick + count - 1 (each at k + 1/2)."""
        ticks = first_tick + 0.5 + np.arange(count, dtype=np.float64)
        out = np.full(count, self.resting_hz)
        f_before = self.resting_hz
        for segment in self.segments:
            out[ticks >= segment.start_tick] = f_before  # hold the last end f in a gap
            inside = (ticks >= segment.start_tick) & (ticks < segment.end_tick)
            if inside.any():
                u = (ticks[inside] - segment.start_tick) / segment.duration_ticks
                out[inside] = segment.start_hz + (segment.end_hz - segment.start_hz) * u
            f_before = segment.end_hz
            out[ticks >= segment.end_tick] = f_before
        return out
