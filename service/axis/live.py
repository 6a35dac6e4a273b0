"""What an axis shows while it runs: live status values and decimated telemetry payloads."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from piezo_ilc.drivers.stream import TelemetryBatch
from piezo_ilc.service.api.models import TelemetryPayload
from piezo_ilc.service.axis.window import TrialRecorder
from piezo_ilc.service.learning import tracking_error
from piezo_ilc.service.observer import DaemonObserver

TELEMETRY_PERIOD_S = 0.1  # decimated telemetry payloads, at most 10 per second


@dataclass
class LiveValues:
    """The latest motion values the status payload shows (written by the telemetry path)."""

    trial_progress: float = 0.0
    alpha_rad: float = 0.0
    position_m: float | None = None  # user frame (after zero); None: not known
    machine_position_m: float | None = None  # the board's encoder, machine frame
    offset_m: float = 0.0  # the user zero in the machine frame
    frame_known: bool = False
    target_position_m: float | None = None  # operation: where the loop takes the mover
    in_position: bool = False


class TelemetryPublisher:
    """Per trial (or operation run): updates ``LiveValues`` on every batch, and publishes
    every ``decimation``-th sample of the stream (no gaps between batches), gathered into
    one payload at most every ``TELEMETRY_PERIOD_S``, with the tracking error of those
    samples (``service.learning.tracking_error``: offset removed)."""

    def __init__(
        self,
        actuator: str,
        metres_per_count: float,
        step_size: float,
        decimation: int,
        live: LiveValues,
        observer: DaemonObserver,
        recorder: TrialRecorder | None,
    ) -> None:
        self._actuator = actuator
        self._metres_per_count = metres_per_count
        self._step_size = step_size
        self._decimation = decimation
        self._live = live
        self._observer = observer
        self._recorder = recorder
        self._last = -float("inf")
        self._phase = 0  # samples to skip at the start of the next batch
        self._pending: list[tuple[np.ndarray, np.ndarray, np.ndarray]] = []

    def feed(self, chunk: TelemetryBatch, now: float) -> None:
        """Take one batch received at loop time ``now`` [s]."""
        n = chunk.alpha.size
        if n == 0:
            return
        mpc = self._metres_per_count
        live = self._live
        live.alpha_rad = float(chunk.alpha[-1])
        machine = float(chunk.counts[-1]) * mpc
        live.machine_position_m = machine
        live.position_m = machine - live.offset_m if live.frame_known else None
        recorder = self._recorder
        if recorder is not None:
            live.trial_progress = recorder.progress()
        step = self._decimation
        picked = slice(self._phase, None, step)
        self._phase = (self._phase - n) % step
        self._pending.append((chunk.time_s[picked], chunk.alpha[picked], chunk.counts[picked]))
        if now - self._last < TELEMETRY_PERIOD_S:
            return
        self._last = now
        time_s = np.concatenate([p[0] for p in self._pending])
        alpha = np.concatenate([p[1] for p in self._pending])
        position = np.concatenate([p[2] for p in self._pending]).astype(np.float64) * mpc
        self._pending.clear()
        if alpha.size == 0:
            return
        error = (
            tracking_error(alpha, position, self._step_size)
            if alpha.size >= 2
            else np.zeros_like(alpha)
        )
        self._observer.on_telemetry(
            TelemetryPayload(
                actuator=self._actuator,
                time_s=time_s.tolist(),
                alpha_rad=alpha.tolist(),
                position_m=position.tolist(),
                error_m=error.tolist(),
            )
        )
