"""What an axis shows while it runs: live status values and decimated telemetry payloads."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from piezo_ilc.drivers.stream import TelemetryBatch
from piezo_ilc.service.api.models import TelemetryPayload
from piezo_ilc.service.axis.window import TrialRecorder
from piezo_ilc.service.learning import Learner
from piezo_ilc.service.observer import DaemonObserver

TELEMETRY_PERIOD_S = 0.1  # decimated telemetry payloads, at most 10 per second


@dataclass
class LiveValues:
    """The latest motion values the status payload shows (written by the telemetry path)."""

    trial_progress: float = 0.0
    alpha_rad: float = 0.0
    position_m: float = 0.0
    target_position_m: float | None = None  # operation: where the loop takes the mover
    in_position: bool = False


class TelemetryPublisher:
    """Per trial (or operation run): updates ``LiveValues`` on every batch and publishes
    every ``decimation``-th sample at most every ``TELEMETRY_PERIOD_S``, with the learner's
    tracking error relative to the trial's first sample (without a recorder, to the
    payload's first sample)."""

    def __init__(
        self,
        actuator: str,
        metres_per_count: float,
        learner: Learner,
        decimation: int,
        live: LiveValues,
        observer: DaemonObserver,
        recorder: TrialRecorder | None,
    ) -> None:
        self._actuator = actuator
        self._metres_per_count = metres_per_count
        self._learner = learner
        self._decimation = decimation
        self._live = live
        self._observer = observer
        self._recorder = recorder
        self._last = -float("inf")

    def feed(self, chunk: TelemetryBatch, now: float) -> None:
        """Take one batch received at loop time ``now`` [s]."""
        if chunk.alpha.size == 0:
            return
        mpc = self._metres_per_count
        live = self._live
        live.alpha_rad = float(chunk.alpha[-1])
        live.position_m = float(chunk.counts[-1]) * mpc
        recorder = self._recorder
        if recorder is not None:
            live.trial_progress = recorder.progress()
        if now - self._last < TELEMETRY_PERIOD_S:
            return
        self._last = now
        step = self._decimation
        alpha = chunk.alpha[::step]
        position = chunk.counts[::step].astype(np.float64) * mpc
        origin = None if recorder is None else recorder.origin  # the trial's first sample
        a0, y0 = (
            (origin[0], origin[1] * mpc)
            if origin is not None
            else (float(alpha[0]), float(position[0]))
        )
        # the error is measured from the origin: prepend it, drop it from the result
        error = self._learner.error_of(np.r_[a0, alpha], np.r_[y0, position])[1:]
        self._observer.on_telemetry(
            TelemetryPayload(
                actuator=self._actuator,
                time_s=chunk.time_s[::step].tolist(),
                alpha_rad=alpha.tolist(),
                position_m=position.tolist(),
                error_m=error.tolist(),
            )
        )
