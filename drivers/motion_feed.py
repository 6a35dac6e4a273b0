"""Host side of the board's motion queue: timed segments sent ahead of the board's clock.

The board walks only what is in its queue (PROTOCOL.md, "Motion queue"), so host jitter
costs nothing while the queue is ahead. :class:`MotionFeeder` keeps a mirror of what it
queued (:class:`drivers.protocol.motion.MotionPlan`, the board's own rule), estimates the
board's clock from telemetry (:class:`BoardClock`), and

- ``walk(hz)``: walks at ``hz`` from ``lead`` ahead on, and keeps the queue topped up at
  least ``lead`` ahead while the walk goes on (the run task, every FEED_PERIOD_S);
- ``queue(plan)``: a finite motion (a move) queued whole at once, ``lead`` ahead, so a
  host stall during it changes nothing;
- sends HOST_ALIVE every ALIVE_PERIOD_S (the board's liveness timeout);
- records what it saw: the smallest lead left at a top-up, the largest gap between two
  runs of its task (the host stall it absorbed), segments sent.

Everything here runs on the client's loop; sending is synchronous (python-can ``send``).
"""

from __future__ import annotations

import asyncio
import math
import time
from collections import deque
from collections.abc import Callable, Sequence
from dataclasses import dataclass

from piezo_ilc.drivers.errors import BusError, ProtocolError
from piezo_ilc.drivers.protocol import codec
from piezo_ilc.drivers.protocol.constants import (
    HOLD_ID,
    HOST_ALIVE_ID,
    SAMPLE_RATE_HZ,
    SEGMENT_ID,
    SEGMENT_MAX_TICKS,
    SEGMENT_QUEUE_CAPACITY,
    HoldMode,
    SegmentRefusal,
)
from piezo_ilc.drivers.protocol.motion import MotionPlan

# How often the feeder looks at the queue: well inside the lead, so a top-up is due long
# before the queue runs dry even when a run is late by a few periods.
FEED_PERIOD_S = 0.05
# HOST_ALIVE rate: ten per second against a liveness timeout of a second by default.
ALIVE_PERIOD_S = 0.1
# A walk is queued in chunks of this length (few frames, and a change of f truncates the
# queue anyway, so a long chunk costs nothing).
WALK_CHUNK_S = 0.25
# Default lead: how far ahead of the board's clock a change takes effect and the queue is
# kept. Larger than the stalls of a loaded 2-core lab PC (see benchmarks/bench_board_timed.py).
DEFAULT_LEAD_S = 0.25
# A long motion (a slow jog across the travel) has more pieces than the board queues: the
# rest waits on the host and goes out as the queue drains, this many slots kept free.
QUEUE_SLOTS_KEPT = 2
# A top-up whose queue end is closer than this to the board's clock (or past it: the
# host stalled and the board stopped on its own) starts afresh ``lead`` ahead instead.
MIN_SEND_MARGIN_S = 0.02
# Telemetry arrivals the clock estimate keeps (about 2 s of frames' worth of batches).
CLOCK_NOTES = 64


class BoardClock:
    """The board's sample clock, estimated on the host from telemetry arrivals.

    Each note pairs a sample index with the host's monotonic time it arrived; the board's
    clock now is the host time plus the largest offset seen recently (a late arrival —
    a delayed notifier, a busy loop — only makes an offset smaller, never larger).
    """

    def __init__(self, clock: Callable[[], float] = time.monotonic) -> None:
        self._clock = clock
        self._offsets: deque[float] = deque(maxlen=CLOCK_NOTES)

    def note(self, sample_index: int, arrived_s: float) -> None:
        self._offsets.append(sample_index - arrived_s * SAMPLE_RATE_HZ)

    def reset(self) -> None:
        self._offsets.clear()

    @property
    def known(self) -> bool:
        return bool(self._offsets)

    def now(self) -> int:
        """The board's sample index now (estimate; ProtocolError before any telemetry)."""
        if not self._offsets:
            raise ProtocolError("the board's clock is not known yet (no telemetry)")
        return math.floor(self._clock() * SAMPLE_RATE_HZ + max(self._offsets))


@dataclass(frozen=True)
class TimedSegment:
    """One segment of a planned motion: ``duration_s`` ending at ``end_hz``."""

    duration_s: float
    end_hz: float


@dataclass(frozen=True)
class TrackedTarget:
    """Where the board's own loop (HOLD, mode TRACK) takes a queued motion: the encoder
    counts at its end, the counts per cycle of α, the loop's gain and correction limit."""

    target_counts: int
    counts_per_cycle: int
    gain_per_s: int
    max_correction_hz: float


@dataclass
class FeedStats:
    """What the feeder saw (for the status, the benchmarks and the tests)."""

    segments_sent: int = 0
    min_lead_s: float | None = None  # smallest lead left when a walk was topped up
    max_gap_s: float = 0.0  # largest gap between two runs of the feed task
    pieces_dropped: int = 0  # pieces of a long motion whose start passed before they went out
    margins: deque[float] | None = None  # segment start - board clock, when each was sent
    leads: deque[float] | None = None  # recent leads at top-ups (median for the bench)

    def __post_init__(self) -> None:
        self.leads = deque(maxlen=4096)
        self.margins = deque(maxlen=4096)

    def note_lead(self, lead_s: float) -> None:
        assert self.leads is not None
        self.leads.append(lead_s)
        if self.min_lead_s is None or lead_s < self.min_lead_s:
            self.min_lead_s = lead_s

    def reset_window(self) -> None:
        """Start a new measurement window (the bench measures per phase)."""
        assert self.leads is not None and self.margins is not None
        self.leads.clear()
        self.margins.clear()
        self.min_lead_s = None
        self.max_gap_s = 0.0


class MotionFeeder:
    """Sends one board's motion segments (see the module docstring)."""

    def __init__(self, send: Callable[[int, bytes], None], clock: BoardClock, *,
                 lead_s: float = DEFAULT_LEAD_S,
                 on_bus_error: Callable[[BusError], None]) -> None:
        if not (math.isfinite(lead_s) and 0.02 <= lead_s <= 5.0):
            raise ProtocolError(f"lead {lead_s!r} s outside 0.02..5 s")
        self._send = send
        self.clock = clock
        self.lead_s = lead_s
        self._on_bus_error = on_bus_error
        self.plan = MotionPlan(SEGMENT_QUEUE_CAPACITY)  # the mirror of the board's queue
        self.walk_hz: float | None = None  # a walk that goes on: top it up
        # pieces of a queued motion the board has no room for yet (start tick, ticks, end f)
        self._waiting: deque[tuple[int, int, float]] = deque()
        self._streamed = False
        self._track: TrackedTarget | None = None
        self._walk_since = 0  # the tick the current walk's f took effect
        self.stats = FeedStats()
        self._alive_counter = 0
        self._last_alive = -math.inf
        self._last_run: float | None = None

    # -- what the host asks for --------------------------------------------------------
    @property
    def lead_ticks(self) -> int:
        return round(self.lead_s * SAMPLE_RATE_HZ)

    def commanded_hz(self) -> float:
        """f the queue runs at the far end of what it holds (what the host asked for)."""
        return self.walk_hz if self.walk_hz is not None else self.plan.end_hz

    def walk(self, hz: float, at_tick: int | None = None) -> int:
        """Walk at ``hz`` from ``lead`` ahead on (0: stop there), or from ``at_tick`` when
        that is later (a change scheduled ahead: the end of a trial); the tick it takes
        effect."""
        now = self.clock.now()
        start = now + self.lead_ticks
        if at_tick is not None and at_tick > now + round(MIN_SEND_MARGIN_S * SAMPLE_RATE_HZ):
            start = at_tick
        if self.walk_hz is not None and codec.quantize_step_frequency(hz) == self.walk_hz:
            return self._walk_since  # walking at it already: a repeat queues nothing
        end = self.plan.end_tick
        if hz == 0.0 and self.walk_hz is None and (end is None or end <= now):
            return now  # standing already: nothing to queue (nor to refuse on an idle board)
        self._walk_since = start
        if self.walk_hz is not None:  # the walk goes on at its f up to the change
            self._extend_walk(start, now)
        hz = codec.quantize_step_frequency(hz)
        self._waiting.clear()
        self._track = None
        self._queue_at(start, [(1, hz)])
        self.walk_hz = hz if hz != 0.0 else None
        self._top_up(start)
        return start

    def queue(self, segments: Sequence[TimedSegment], start_tick: int | None = None, *,
              streamed: bool = False, track: TrackedTarget | None = None) -> int:
        """Queue a finite motion from ``start_tick`` (default: ``lead`` ahead); it ends
        where its last segment ends (the walk, if any, is over). The start tick.

        ``streamed``: send it only ``lead`` ahead as the board walks it (a jog: a host
        stall longer than the lead then stops the board, as a walk's does), instead of
        whole at once (a move: a stall during it changes nothing). ``track``: the board's
        loop tracks the motion onto that target; sent after the segments, and for a
        streamed motion again with each piece, aimed at where the queued part ends (the
        board knows only what it holds)."""
        now = self.clock.now()
        start = now + self.lead_ticks if start_tick is None else start_tick
        pieces: list[tuple[int, float]] = []
        f = self.plan.frequency_at(start)
        for segment in segments:
            if not (math.isfinite(segment.duration_s) and segment.duration_s >= 0.0):
                raise ProtocolError(f"segment duration {segment.duration_s!r} s")
            ticks = max(1, round(segment.duration_s * SAMPLE_RATE_HZ))
            longest = round(WALK_CHUNK_S * SAMPLE_RATE_HZ) if streamed else SEGMENT_MAX_TICKS
            pieces.extend(_split(ticks, f, segment.end_hz, longest))
            f = segment.end_hz
        self.walk_hz = None
        self._waiting.clear()
        self._streamed = streamed
        self._track = track
        tick = start
        timed: list[tuple[int, int, float]] = []
        for duration, end_hz in pieces:
            timed.append((tick, duration, end_hz))
            tick += duration
        room = max(1, SEGMENT_QUEUE_CAPACITY - QUEUE_SLOTS_KEPT - self._kept_before(start))
        if streamed:  # what starts within lead + two feed periods goes out now
            horizon = now + self.lead_ticks + round(2 * FEED_PERIOD_S * SAMPLE_RATE_HZ)
            room = min(room, max(1, sum(1 for t, _, _ in timed if t < horizon)))
        now_pieces, self._waiting = timed[:room], deque(timed[room:])
        self._queue_at(start, [(d, f) for _, d, f in now_pieces])
        self._send_track()
        return start

    def forget(self) -> None:
        """The board's queue was cleared (STOP, e-stop, disable, reset): so is the mirror."""
        self.plan.clear()
        self.walk_hz = None
        self._waiting.clear()
        self._track = None

    def stopping(self, deceleration_hz_per_s: float) -> None:
        """A STOP went out: mirror the board's ramp to 0 from now."""
        self.walk_hz = None
        self._waiting.clear()
        self._track = None
        if self.clock.known:
            self.plan.stop_at(self.clock.now(), deceleration_hz_per_s)
        else:
            self.plan.clear()

    def board_stopped(self, tick: int, deceleration_hz_per_s: float) -> None:
        """The board stopped on its own by ``tick`` (underrun, host timeout): the mirror
        ramps down there too; a finite motion is void, a walk starts again lead ahead
        (its next top-up finds the queue dry)."""
        self._waiting.clear()
        self._track = None
        self.plan.stop_at(min(tick, self.clock.now()), deceleration_hz_per_s)

    def lead_now_s(self) -> float:
        """How far ahead of the board's clock the queue reaches now (0: empty)."""
        end = self.plan.end_tick
        if end is None or not self.clock.known:
            return 0.0
        return max(0, end - self.clock.now()) / SAMPLE_RATE_HZ

    # -- the task ----------------------------------------------------------------------
    async def run(self) -> None:
        loop = asyncio.get_running_loop()
        while True:
            now = loop.time()
            if self._last_run is not None:
                self.stats.max_gap_s = max(self.stats.max_gap_s, now - self._last_run)
            self._last_run = now
            try:
                if now - self._last_alive >= ALIVE_PERIOD_S:
                    self._send(HOST_ALIVE_ID, codec.encode_host_alive(self._alive_counter))
                    self._alive_counter = (self._alive_counter + 1) & 0xFF
                    self._last_alive = now
                if self.walk_hz is not None and self.clock.known:
                    self._top_up(self.clock.now())
                if self._waiting and self.clock.known:
                    self._send_waiting()
            except BusError as exc:
                self._on_bus_error(exc)
            except ProtocolError:
                # a waiting piece whose start passed while the host stalled: the board's
                # queue ran dry before it (an underrun, which the board reports); the rest
                # of that motion is void
                self.stats.pieces_dropped += len(self._waiting) + 1
                self._waiting.clear()
            await asyncio.sleep(FEED_PERIOD_S)

    # -- internals ---------------------------------------------------------------------
    def _kept_before(self, start: int) -> int:
        """Queued segments that a new motion from ``start`` keeps (those starting before)."""
        return sum(1 for segment in self.plan.segments if segment.start_tick < start)

    def _send_waiting(self) -> None:
        now = self.clock.now()
        self.plan.drop_done(now)
        horizon = now + self.lead_ticks + round(2 * FEED_PERIOD_S * SAMPLE_RATE_HZ)
        sent = False
        while self._waiting and len(self.plan) < SEGMENT_QUEUE_CAPACITY - QUEUE_SLOTS_KEPT:
            if self._streamed and self._waiting[0][0] >= horizon:
                break
            tick, duration, end_hz = self._waiting.popleft()
            self._queue_at(tick, [(duration, end_hz)])
            sent = True
        if sent:
            self._send_track()

    def _send_track(self) -> None:
        """HOLD TRACK aimed at the end of what the board holds of the tracked motion."""
        track = self._track
        if track is None:
            return
        f = self.plan.end_hz
        waiting_cycles = 0.0
        for _, duration, end_hz in self._waiting:
            waiting_cycles += 0.5 * (f + end_hz) * duration / SAMPLE_RATE_HZ
            f = end_hz
        target = track.target_counts - round(track.counts_per_cycle * waiting_cycles)
        frame = codec.make_hold(target, track.counts_per_cycle, track.gain_per_s,
                                HoldMode.TRACK, track.max_correction_hz)
        self._send(HOLD_ID, codec.encode_hold(frame))

    def _extend_walk(self, until: int, now: int) -> None:
        """Queue the current walk's f up to ``until`` (a change scheduled beyond the end)."""
        assert self.walk_hz is not None
        chunk = round(WALK_CHUNK_S * SAMPLE_RATE_HZ)
        while (self.plan.end_tick or now) < until and len(self.plan) < SEGMENT_QUEUE_CAPACITY - 1:
            end = self.plan.end_tick
            start = end if end is not None and end > now else now + self.lead_ticks
            self._queue_at(start, [(chunk, self.walk_hz)])

    def _top_up(self, now: int) -> None:
        """Keep a walk queued at least lead + one feed period ahead of ``now``."""
        if self.walk_hz is None:
            return
        end = self.plan.end_tick
        if end is not None:
            self.stats.note_lead(max(0, end - now) / SAMPLE_RATE_HZ)
        horizon = now + self.lead_ticks + round(2 * FEED_PERIOD_S * SAMPLE_RATE_HZ)
        chunk = round(WALK_CHUNK_S * SAMPLE_RATE_HZ)
        margin = round(MIN_SEND_MARGIN_S * SAMPLE_RATE_HZ)
        while (self.plan.end_tick or now) < horizon and len(self.plan) < SEGMENT_QUEUE_CAPACITY:
            end = self.plan.end_tick
            # a queue that ran dry (the host stalled) starts again lead ahead, from rest
            start = end if end is not None and end >= now + margin else now + self.lead_ticks
            self._queue_at(start, [(chunk, self.walk_hz)])

    def _queue_at(self, start: int, pieces: Sequence[tuple[int, float]]) -> None:
        now = self.clock.now()
        self.plan.drop_done(now)
        tick = start
        for duration, end_hz in pieces:
            frame = codec.make_segment(tick, duration, end_hz)
            refusal = self.plan.insert(tick, duration, frame.end_hz, now)
            if refusal is not SegmentRefusal.NONE:
                raise ProtocolError(f"segment at tick {tick} not queued: {refusal.name}")
            self._send(SEGMENT_ID, codec.encode_segment(frame))
            self.stats.segments_sent += 1
            assert self.stats.margins is not None
            self.stats.margins.append((tick - now) / SAMPLE_RATE_HZ)
            tick += duration


def _split(ticks: int, start_hz: float, end_hz: float,
           longest: int = SEGMENT_MAX_TICKS) -> list[tuple[int, float]]:
    """A linear segment of ``ticks`` as pieces of at most ``longest`` ticks each."""
    pieces: list[tuple[int, float]] = []
    done = 0
    while done < ticks:
        step = min(longest, ticks - done)
        done += step
        pieces.append((step, start_hz + (end_hz - start_hz) * done / ticks))
    return pieces
