"""Operator test rig: a daemon on simulated boards with its Zenoh surface on loopback."""

from __future__ import annotations

import asyncio
import os
import subprocess
import sys
import uuid
from collections.abc import AsyncIterator, Callable, Iterator
from contextlib import asynccontextmanager, contextmanager
from pathlib import Path
from typing import Any

import can

from piezo_ilc.service.config import DaemonConfig, config_from_mapping
from piezo_ilc.service.daemon import Daemon
from piezo_ilc.service.zenoh_api.server import OperatorSurface, attach
from piezo_ilc.service.zenoh_api.settings import ZenohSettings
from piezo_ilc.sim_bus.board import SimulatedBoard

REPO = Path(__file__).resolve().parents[2]
STATE_TIMEOUT_S = 60.0  # generous: two shared cores
CLI_TIMEOUT_S = 90.0


def zenoh_settings(port: int, **overrides: Any) -> ZenohSettings:
    return ZenohSettings(listen=[f"tcp/127.0.0.1:{port}"], **overrides)


def actuator_entry(name: str, channel: str, **campaign: Any) -> dict[str, Any]:
    return {
        "name": name,
        "node_id": 1,
        "fd": True,
        "bus": {"interface": "virtual", "channel": channel, "fd": True},
        "campaign": {
            "trials": 6,
            "step_frequencies_hz": [10.0],
            "cycles_per_trial": 3,
            "settle_s": 0.05,
            **campaign,
        },
    }


def daemon_config(tmp_path: Path, port: int, actuators: list[dict[str, Any]]) -> DaemonConfig:
    return config_from_mapping(
        {
            "ledger": {"path": str(tmp_path / "ledger.sqlite3")},
            "status_period_s": 0.25,
            "zenoh": {"listen": [f"tcp/127.0.0.1:{port}"]},
            "actuators": actuators,
        },
        source="operator-test",
    )


@contextmanager
def simulated_boards(count: int = 1) -> Iterator[str]:
    """Started simulated boards (node ids 1..count) on a fresh virtual channel."""
    channel = f"operator-test-{uuid.uuid4().hex[:8]}"
    buses: list[can.BusABC] = []
    started: list[SimulatedBoard] = []
    try:
        for index in range(count):
            bus = can.Bus(interface="virtual", channel=channel)
            buses.append(bus)
            board = SimulatedBoard(bus, node_id=index + 1, fd=True, seed=index)
            board.start()
            started.append(board)
        yield channel
    finally:
        for board in started:
            board.stop()
        for bus in buses:
            bus.shutdown()


@asynccontextmanager
async def running_daemon(config: DaemonConfig) -> AsyncIterator[tuple[Daemon, OperatorSurface]]:
    daemon = Daemon(config)
    await daemon.start()
    surface: OperatorSurface | None = None
    try:
        surface = await attach(daemon, config.zenoh)
        yield daemon, surface
    finally:
        if surface is not None:
            await surface.close()
        await daemon.stop()


async def run_cli(*argv: str, timeout_s: float = CLI_TIMEOUT_S) -> subprocess.CompletedProcess[str]:
    """`piezo-ilc ARGV` in a separate process, without blocking the daemon's loop."""

    def call() -> subprocess.CompletedProcess[str]:
        return subprocess.run(
            [sys.executable, "-m", "piezo_ilc.service.cli.main", *argv],
            cwd=REPO,
            capture_output=True,
            text=True,
            timeout=timeout_s,
            env={**os.environ, "PYTHONUNBUFFERED": "1"},
        )

    return await asyncio.to_thread(call)


async def wait_for(
    predicate: Callable[[], bool], what: str, timeout_s: float = STATE_TIMEOUT_S
) -> None:
    loop = asyncio.get_running_loop()
    deadline = loop.time() + timeout_s
    while not predicate():
        if loop.time() > deadline:
            raise AssertionError(f"timed out after {timeout_s} s waiting for {what}")
        await asyncio.sleep(0.02)
