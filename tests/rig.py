"""The one test rig: simulated boards on an in-process virtual bus and a daemon configured
for them (the operator tests add the Zenoh surface on top, tests/operator/rig.py)."""

from __future__ import annotations

import asyncio
import uuid
from collections.abc import AsyncIterator, Callable, Iterator
from contextlib import asynccontextmanager, contextmanager
from pathlib import Path
from typing import Any

import can

from piezo_ilc.service.api.models import (
    AxisState,
    StatusPayload,
    TelemetryPayload,
    TrialPayload,
    WaveformPayload,
)
from piezo_ilc.service.axis import Axis
from piezo_ilc.service.config import DaemonConfig, config_from_mapping
from piezo_ilc.service.daemon import Daemon
from piezo_ilc.sim_bus.board import SimulatedBoard

# Deadlines are generous: the machine is shared and has two cores.
STATE_TIMEOUT_S = 60.0


class Recorder:
    """A DaemonObserver that keeps every payload."""

    def __init__(self) -> None:
        self.statuses: list[StatusPayload] = []
        self.trials: list[TrialPayload] = []
        self.waveforms: list[WaveformPayload] = []
        self.telemetry: list[TelemetryPayload] = []

    def on_status(self, payload: StatusPayload) -> None:
        self.statuses.append(payload)

    def on_trial(self, payload: TrialPayload) -> None:
        self.trials.append(payload)

    def on_waveform(self, payload: WaveformPayload) -> None:
        self.waveforms.append(payload)

    def on_telemetry(self, payload: TelemetryPayload) -> None:
        self.telemetry.append(payload)

    def trials_of(self, actuator: str) -> list[TrialPayload]:
        return [t for t in self.trials if t.actuator == actuator]


def actuator(name: str, channel: str, node_id: int = 1, **overrides: Any) -> dict[str, Any]:
    """One [[actuators]] entry on the virtual ``channel`` (FD), short trials by default."""
    entry: dict[str, Any] = {
        "name": name,
        "node_id": node_id,
        "fd": True,
        "bus": {"interface": "virtual", "channel": channel, "fd": True},
        "campaign": {"trials": 4, "step_frequencies_hz": [10.0], "cycles_per_trial": 3,
                     "settle_s": 0.05},
    }
    for key, value in overrides.items():
        if isinstance(value, dict) and isinstance(entry.get(key), dict):
            entry[key] = {**entry[key], **value}
        else:
            entry[key] = value
    return entry


def daemon_config(tmp_path: Path, actuators: list[dict[str, Any]], **top: Any) -> DaemonConfig:
    data: dict[str, Any] = {
        "ledger": {"path": str(tmp_path / "ledger.sqlite3")},
        "zenoh_enabled": False,
        "status_period_s": 0.5,
        "actuators": actuators,
    }
    data.update(top)
    return config_from_mapping(data, source="test")


@contextmanager
def boards(
    *node_ids: int, seed: int = 0, fd: bool = True, **kwargs: Any
) -> Iterator[tuple[str, list[SimulatedBoard]]]:
    """Started simulated boards (FD unless ``fd=False``) on a fresh virtual channel."""
    channel = f"daemon-test-{uuid.uuid4().hex[:8]}"
    buses: list[can.BusABC] = []
    started: list[SimulatedBoard] = []
    try:
        for index, node in enumerate(node_ids):
            # one bus object per board: python-can allows one notifier per bus
            bus = can.Bus(interface="virtual", channel=channel)
            buses.append(bus)
            board = SimulatedBoard(bus, node_id=node, fd=fd, seed=seed + index, **kwargs)
            board.start()
            started.append(board)
        yield channel, started
    finally:
        for board in started:
            board.stop()
        for bus in buses:
            bus.shutdown()


async def wait_for(predicate: Callable[[], bool], what: str,
                   timeout_s: float = STATE_TIMEOUT_S) -> None:
    """Poll ``predicate`` until true; fail with ``what`` after ``timeout_s``."""
    loop = asyncio.get_running_loop()
    deadline = loop.time() + timeout_s
    while not predicate():
        if loop.time() > deadline:
            raise AssertionError(f"timed out after {timeout_s} s waiting for {what}")
        await asyncio.sleep(0.02)


async def wait_state(axis: Axis, *states: AxisState, timeout_s: float = STATE_TIMEOUT_S) -> None:
    await wait_for(lambda: axis.state in states,
                   f"{axis.name} in {[s.value for s in states]} (is {axis.state.value}, "
                   f"reason {axis.reason!r})", timeout_s)


@asynccontextmanager
async def running_daemon(config: DaemonConfig) -> AsyncIterator[tuple[Daemon, Recorder]]:
    """A started daemon with a ``Recorder`` attached; stopped on leaving the block."""
    recorder = Recorder()
    daemon = Daemon(config)
    daemon.add_observer(recorder)
    await daemon.start()
    try:
        yield daemon, recorder
    finally:
        await daemon.stop()
