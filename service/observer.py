"""What the daemon tells the world: the observer protocol and a safe fan-out."""

from __future__ import annotations

import logging
from typing import Protocol

from piezo_ilc.service.api.models import (
    StatusPayload,
    TelemetryPayload,
    TrialPayload,
    WaveformPayload,
)

log = logging.getLogger(__name__)


class DaemonObserver(Protocol):
    """Receives the daemon's payloads; called on the event loop, must not block."""

    def on_status(self, payload: StatusPayload) -> None: ...

    def on_trial(self, payload: TrialPayload) -> None: ...

    def on_waveform(self, payload: WaveformPayload) -> None: ...

    def on_telemetry(self, payload: TelemetryPayload) -> None: ...


class ObserverFanout:
    """Calls every registered observer; an observer that raises is logged and counted,
    never allowed to break the axis that produced the payload."""

    def __init__(self) -> None:
        self._observers: list[DaemonObserver] = []
        self.failures = 0

    def add(self, observer: DaemonObserver) -> None:
        self._observers.append(observer)

    def remove(self, observer: DaemonObserver) -> None:
        if observer in self._observers:
            self._observers.remove(observer)

    def _call(self, method: str, payload: object) -> None:
        for observer in list(self._observers):
            try:
                getattr(observer, method)(payload)
            except Exception:  # an observer bug must not stop the actuator
                self.failures += 1
                log.exception(
                    "observer failed", extra={"observer": repr(observer), "method": method}
                )

    def on_status(self, payload: StatusPayload) -> None:
        self._call("on_status", payload)

    def on_trial(self, payload: TrialPayload) -> None:
        self._call("on_trial", payload)

    def on_waveform(self, payload: WaveformPayload) -> None:
        self._call("on_waveform", payload)

    def on_telemetry(self, payload: TelemetryPayload) -> None:
        self._call("on_telemetry", payload)
