"""The publisher never blocks the caller, drops and counts when the network stalls."""

from __future__ import annotations

import threading
import time

from piezo_ilc.service.api.models import AxisState, StatusPayload, TelemetryPayload, TrialPayload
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


def telemetry(i: int, samples: int = 1) -> TelemetryPayload:
    times = [float(i) + k / 1000 for k in range(samples)]
    zeros = [0.0] * samples
    return TelemetryPayload(
        actuator="x", time_s=times, alpha_rad=zeros, position_m=zeros, error_m=zeros
    )


def trial(i: int) -> TrialPayload:
    return TrialPayload(
        actuator="x",
        campaign_id=1,
        trial_index=i,
        iteration=i,
        profile="constant 10 Hz",
        mean_step_frequency_hz=10.0,
        samples_received=1,
        samples_lost=0,
        metrics=None,
        update_applied=False,
        time_unix_s=0.0,
    )


def test_a_stalled_network_drops_and_counts_instead_of_blocking() -> None:
    session = StalledSession()
    publisher = ZenohPublisher(session, KeySpace("piezo"))  # type: ignore[arg-type]
    publisher.start()
    try:
        publisher.on_trial(trial(0))
        assert session.entered.wait(10)  # the worker holds trial 0 inside put()
        extra = 100
        for i in range(1, QUEUE_CAPACITY + extra + 1):
            publisher.on_trial(trial(i))  # returns at once although put() is stuck
        assert publisher.counters.dropped == extra
    finally:
        session.release.set()
        publisher.close()
        publisher.close()  # idempotent
    assert publisher.counters.published == QUEUE_CAPACITY + 1
    assert [key for key, _ in session.puts] == ["piezo/x/trial"] * (QUEUE_CAPACITY + 1)
    assert TrialPayload.model_validate_json(session.puts[0][1]) == trial(0)
    publisher.on_trial(trial(-1))  # after close: ignored, not an error
    assert publisher.counters.published == QUEUE_CAPACITY + 1


class TelemetrySession:
    def __init__(self) -> None:
        self.puts: list[TelemetryPayload] = []

    def put(self, key: str, data: bytes, **_: object) -> None:
        assert key == "piezo/x/telemetry"
        self.puts.append(TelemetryPayload.model_validate_json(data))


def test_telemetry_is_batched_at_a_few_messages_a_second() -> None:
    session = TelemetrySession()
    now = [0.0]
    publisher = ZenohPublisher(session, KeySpace("piezo"), clock=lambda: now[0])  # type: ignore[arg-type]
    publisher.start()
    try:
        # 10 decimated chunks a second for 2 s, 3 samples each (as the daemon feeds them).
        for i in range(20):
            publisher.on_telemetry(telemetry(i, samples=3))
            now[0] += 0.1
        time.sleep(0.2)
        big = publisher_module.TELEMETRY_BATCH_MAX_SAMPLES
        publisher.on_telemetry(telemetry(100, samples=big))  # a full batch goes at once
    finally:
        publisher.close()  # the last partial batch is flushed, not lost
    sizes = [len(p.time_s) for p in session.puts]
    assert sum(sizes) == 20 * 3 + big
    period = publisher_module.TELEMETRY_BATCH_PERIOD_S
    assert len(sizes) <= 2 / period + 2, sizes  # not one message per chunk
    assert max(sizes[:-1]) >= 15, sizes
    times = [t for p in session.puts for t in p.time_s]
    assert times == sorted(times)  # oldest first, nothing reordered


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
