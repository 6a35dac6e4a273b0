"""The publisher never blocks the caller, drops and counts when the network stalls."""

from __future__ import annotations

import threading
import time

from piezo_ilc.service.api.models import AxisState, StatusPayload, TelemetryPayload
from piezo_ilc.service.zenoh_api import publisher as publisher_module
from piezo_ilc.service.zenoh_api.keys import KeySpace
from piezo_ilc.service.zenoh_api.publisher import QUEUE_CAPACITY, ZenohPublisher


class StalledSession:
    """A session whose put blocks until released (a congested or dead link)."""

    def __init__(self) -> None:
        self.release = threading.Event()
        self.entered = threading.Event()
        self.puts: list[tuple[str, bytes]] = []

    def put(self, key: str, data: bytes, **_: object) -> None:
        self.entered.set()
        self.release.wait(30)
        self.puts.append((key, data))


def telemetry(i: int) -> TelemetryPayload:
    return TelemetryPayload(
        actuator="x", time_s=[float(i)], alpha_rad=[0.0], position_m=[0.0], error_m=[0.0]
    )


def test_a_stalled_network_drops_and_counts_instead_of_blocking() -> None:
    session = StalledSession()
    publisher = ZenohPublisher(session, KeySpace("piezo"))  # type: ignore[arg-type]
    publisher.start()
    try:
        publisher.on_telemetry(telemetry(0))
        assert session.entered.wait(10)  # the worker holds sample 0 inside put()
        extra = 100
        for i in range(1, QUEUE_CAPACITY + extra + 1):
            publisher.on_telemetry(telemetry(i))  # returns at once although put() is stuck
        assert publisher.counters.dropped == extra
    finally:
        session.release.set()
        publisher.close()
        publisher.close()  # idempotent
    assert publisher.counters.published == QUEUE_CAPACITY + 1
    assert [key for key, _ in session.puts] == ["piezo/x/telemetry"] * (QUEUE_CAPACITY + 1)
    first = TelemetryPayload.model_validate_json(session.puts[0][1])
    assert first == telemetry(0)
    publisher.on_telemetry(telemetry(-1))  # after close: ignored, not an error
    assert publisher.counters.published == QUEUE_CAPACITY + 1


class RecordingSession:
    def __init__(self) -> None:
        self.puts: list[str] = []

    def put(self, key: str, data: bytes, **_: object) -> None:
        self.puts.append(StatusPayload.model_validate_json(data).state.value)


def test_status_is_rate_limited_but_state_changes_always_go_out() -> None:
    session = RecordingSession()
    now = [100.0]
    publisher = ZenohPublisher(
        session,  # type: ignore[arg-type]
        KeySpace("piezo"),
        clock=lambda: now[0],
    )
    publisher.start()
    try:

        def status(state: AxisState) -> StatusPayload:
            return StatusPayload(actuator="x", state=state, time_unix_s=time.time())

        publisher.on_status(status(AxisState.RUNNING))  # sent
        publisher.on_status(status(AxisState.RUNNING))  # merged: same state, too soon
        publisher.on_status(status(AxisState.PAUSED))  # sent: the state changed
        now[0] += publisher_module.STATUS_MIN_INTERVAL_S
        publisher.on_status(status(AxisState.PAUSED))  # sent: interval elapsed
    finally:
        publisher.close()
    assert session.puts == ["running", "paused", "paused"]
    assert publisher.counters.merged == 1
    latest = publisher.latest_status("x")
    assert latest is not None and latest.state is AxisState.PAUSED
