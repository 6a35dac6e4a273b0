"""Zenoh publisher: a daemon observer that puts status, trial, waveform and telemetry.

The observer methods run on the daemon's event loop. They only serialise the payload
and hand it to a bounded queue; one worker thread owned by the publisher does the Zenoh
``put``. So a slow or congested network can never block an axis: when the queue is full
the sample is dropped and counted (``dropped``).

Telemetry is batched: the samples of one actuator are collected and put as one
``TelemetryPayload`` every ``TELEMETRY_BATCH_PERIOD_S`` (or sooner at
``TELEMETRY_BATCH_MAX_SAMPLES``), instead of one message per decimated sample.
"""

from __future__ import annotations

import contextlib
import queue
import threading
import time
from collections.abc import Callable
from dataclasses import dataclass, field

import zenoh

from piezo_ilc.service.api.models import (
    StatusPayload,
    TelemetryPayload,
    TrialPayload,
    WaveformPayload,
)
from piezo_ilc.service.zenoh_api.keys import KeySpace

QUEUE_CAPACITY = 1024  # puts waiting for the worker; a few seconds of every topic at full rate
STATUS_MIN_INTERVAL_S = 0.2  # status "a few Hz": same-state updates closer than this are merged
WORKER_JOIN_TIMEOUT_S = 5.0  # close() waits this long for the last puts to leave
# Telemetry: a few messages a second are enough for a live plot, and each carries every
# decimated sample since the last (a message per sample cost a put each).
TELEMETRY_BATCH_PERIOD_S = 0.5
TELEMETRY_BATCH_MAX_SAMPLES = 5000  # a batch is put at once when it holds this many


@dataclass
class PublisherCounters:
    """What the publisher did, for tests and the daemon's own status."""

    published: int = 0
    dropped: int = 0
    merged: int = 0
    failed: int = 0
    last_error: str | None = None


@dataclass
class _TelemetryBatch:
    started_at: float
    parts: list[TelemetryPayload] = field(default_factory=list)
    samples: int = 0

    def merged(self) -> TelemetryPayload:
        first = self.parts[0]
        return TelemetryPayload(
            actuator=first.actuator,
            time_s=[t for p in self.parts for t in p.time_s],
            alpha_rad=[a for p in self.parts for a in p.alpha_rad],
            position_m=[y for p in self.parts for y in p.position_m],
            error_m=[e for p in self.parts for e in p.error_m],
        )


@dataclass
class _LatestByActuator:
    status: dict[str, StatusPayload] = field(default_factory=dict)
    waveform: dict[str, WaveformPayload] = field(default_factory=dict)
    status_sent_at: dict[str, float] = field(default_factory=dict)


_STOP = object()


class ZenohPublisher:
    """Implements the daemon's ``DaemonObserver`` protocol on one Zenoh session."""

    def __init__(
        self,
        session: zenoh.Session,
        keys: KeySpace,
        clock: Callable[[], float] = time.monotonic,
    ) -> None:
        self._session = session
        self._clock = clock
        self._keys = keys
        self._queue: queue.Queue[tuple[str, bytes] | object] = queue.Queue(QUEUE_CAPACITY)
        self._latest = _LatestByActuator()
        self._lock = threading.Lock()  # guards _latest (read on Zenoh threads) and _telemetry
        self._telemetry: dict[str, _TelemetryBatch] = {}
        self.counters = PublisherCounters()
        self._worker: threading.Thread | None = None
        self._closed = False

    # -- lifecycle ----------------------------------------------------------------------

    def start(self) -> None:
        """Start the worker thread (idempotent)."""
        if self._worker is not None or self._closed:
            return
        self._worker = threading.Thread(target=self._run, name="zenoh-publisher", daemon=True)
        self._worker.start()

    def close(self) -> None:
        """Flush what is queued, stop the worker (idempotent; blocking, at most a few s)."""
        if self._closed:
            return
        self.flush_telemetry()
        self._closed = True
        worker, self._worker = self._worker, None
        if worker is None:
            return
        # When full, the worker is stuck in put(); it is a daemon thread and dies with us.
        with contextlib.suppress(queue.Full):
            self._queue.put(_STOP, timeout=WORKER_JOIN_TIMEOUT_S)
        worker.join(WORKER_JOIN_TIMEOUT_S)

    # -- DaemonObserver -----------------------------------------------------------------

    def on_status(self, payload: StatusPayload) -> None:
        now = self._clock()
        with self._lock:
            previous = self._latest.status.get(payload.actuator)
            self._latest.status[payload.actuator] = payload
            sent_at = self._latest.status_sent_at.get(payload.actuator, float("-inf"))
            same_state = previous is not None and previous.state == payload.state
            if same_state and now - sent_at < STATUS_MIN_INTERVAL_S:
                self.counters.merged += 1
                return
            self._latest.status_sent_at[payload.actuator] = now
        self._enqueue(self._keys.status(payload.actuator), payload.model_dump_json())

    def on_trial(self, payload: TrialPayload) -> None:
        self._enqueue(self._keys.trial(payload.actuator), payload.model_dump_json())

    def on_waveform(self, payload: WaveformPayload) -> None:
        with self._lock:
            self._latest.waveform[payload.actuator] = payload
        self._enqueue(self._keys.waveform(payload.actuator), payload.model_dump_json())

    def on_telemetry(self, payload: TelemetryPayload) -> None:
        if not payload.time_s:
            return
        now = self._clock()
        with self._lock:
            batch = self._telemetry.setdefault(payload.actuator, _TelemetryBatch(now))
            batch.parts.append(payload)
            batch.samples += len(payload.time_s)
            due = (
                batch.samples >= TELEMETRY_BATCH_MAX_SAMPLES
                or now - batch.started_at >= TELEMETRY_BATCH_PERIOD_S
            )
            if due:
                del self._telemetry[payload.actuator]
        if due:
            self._put_telemetry(batch)

    def flush_telemetry(self, older_than_s: float = 0.0) -> None:
        """Put the telemetry batches collected for at least ``older_than_s``."""
        now = self._clock()
        with self._lock:
            due = [
                actuator
                for actuator, batch in self._telemetry.items()
                if now - batch.started_at >= older_than_s
            ]
            batches = [self._telemetry.pop(actuator) for actuator in due]
        for batch in batches:
            self._put_telemetry(batch)

    def _put_telemetry(self, batch: _TelemetryBatch) -> None:
        merged = batch.merged()
        self._enqueue(self._keys.telemetry(merged.actuator), merged.model_dump_json())

    # -- what the queryables read -------------------------------------------------------

    def latest_status(self, actuator: str) -> StatusPayload | None:
        with self._lock:
            return self._latest.status.get(actuator)

    def latest_waveform(self, actuator: str) -> WaveformPayload | None:
        with self._lock:
            return self._latest.waveform.get(actuator)

    # -- internals ----------------------------------------------------------------------

    def _enqueue(self, key: str, json_text: str) -> None:
        if self._closed:
            return
        try:
            self._queue.put_nowait((key, json_text.encode()))
        except queue.Full:
            self.counters.dropped += 1

    def _run(self) -> None:
        while True:
            # A batch that waited a full period goes out even when no more telemetry comes
            # (the end of a trial), whether the queue is quiet or busy with other topics.
            self.flush_telemetry(TELEMETRY_BATCH_PERIOD_S)
            try:
                item = self._queue.get(timeout=TELEMETRY_BATCH_PERIOD_S)
            except queue.Empty:
                continue
            if item is _STOP:
                return
            assert isinstance(item, tuple)
            key, data = item
            try:
                self._session.put(key, data, encoding=zenoh.Encoding.APPLICATION_JSON)
                self.counters.published += 1
            except zenoh.ZError as exc:  # session closed underneath us, or a transport error
                self.counters.failed += 1
                self.counters.last_error = str(exc)
