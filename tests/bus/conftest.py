"""Bus rigs for the integration suite: python-can virtual (in-process board), two
processes over python-can-remote (server on 127.0.0.1, board in a `piezo-ilc sim`
subprocess), and real SocketCAN vcan0 (marked ``vcan``)."""

from __future__ import annotations

import asyncio
import contextlib
import gc
import itertools
import queue
import subprocess
import sys
import threading
from collections.abc import Callable, Iterator
from dataclasses import dataclass
from pathlib import Path

import can
import numpy as np
import numpy.typing as npt
import pytest

from piezo_ilc.drivers.bus import BusConfig, CanTransport
from piezo_ilc.drivers.client import BoardClient, ClientTimeouts
from piezo_ilc.drivers.protocol.constants import BoardState
from piezo_ilc.sim_bus.board import SimulatedBoard
from piezo_ilc.sim_bus.board_plant import TableFollowingPlant
from tests.conftest import free_tcp_port

REPO = Path(__file__).resolve().parents[2]
# The sim subprocess imports numpy, scipy and python-can before it says it is ready.
SIM_READY_TIMEOUT_S = 60.0
_channels = itertools.count()
# The VM of ../shared/vcan-vm.md has no acceleration: everything is 10-30x slower.
# The simulated board in the VM keeps 1/20 of real time: the host there (Python 10-30x
# slower, sharing the GIL with the board) takes ~150 FD telemetry frames/s, and a board at
# full rate (1429 frames/s) buries every acknowledgement behind a growing backlog.
VM_REAL_TIME_FACTOR = 0.05
VM_TIMEOUTS = ClientTimeouts(connect_s=30.0, board_silent_s=20.0, command_ack_s=20.0,
                             upload_base_s=60.0, upload_per_frame_s=0.2, activation_s=60.0,
                             isotp_s=10.0)


@dataclass
class Rig:
    name: str
    transport: CanTransport
    node_id: int
    fd: bool
    board: SimulatedBoard | None  # None when the board runs in another process
    timeouts: ClientTimeouts | None = None  # generous ones for the slow vcan VM


# Generous bounds for a loaded 2-core machine: behaviour is asserted, not speed.
SETTLE_TIMEOUT_S = 5.0


async def wait_until(predicate: Callable[[], bool], limit_s: float = SETTLE_TIMEOUT_S) -> None:
    """Poll a condition on board or client state (set from other threads)."""
    async with asyncio.timeout(limit_s):
        while not predicate():  # noqa: ASYNC110 (the state lives in other threads)
            await asyncio.sleep(0.01)


async def until_walking(board: BoardClient) -> None:
    """Wait for a heartbeat that shows the board walking."""
    updates = board.status_updates()
    try:
        async for status in updates:
            if status.state is BoardState.WALKING:
                return
    finally:
        updates.close()


async def start_walking(board: BoardClient, hz: float = 10.0,
                        codes: npt.NDArray[np.int16] | None = None) -> int:
    """Upload tables (the reference walk by default) into a free bank, run that bank alone,
    enable and walk at ``hz`` until a heartbeat shows it; returns the bank."""
    result = await board.upload_tables(reference_codes(256) if codes is None else codes)
    await board.activate_bank(result.bank)
    await board.enable()
    board.set_step_frequency(hz)
    await until_walking(board)
    return result.bank


@contextlib.contextmanager
def frozen_heap() -> Iterator[None]:
    """Keep full garbage collections short while a real-time board runs.

    A full (generation 2) collection holds the GIL while it scans every object of the
    process: with the whole test session's objects that measured 140-190 ms on a loaded
    2-core machine, so the host's 20 ms set-point stream fell silent for longer than the
    board's 100 ms watchdog, the board halted and α stood still (the "α not increasing"
    failures of test_walk_on_bus). gc.freeze() moves what exists now out of the
    collector's reach; later collections scan only the objects the test makes.
    """
    gc.collect()
    gc.freeze()
    try:
        yield
    finally:
        gc.unfreeze()


def reference_codes(length: int = 1024) -> npt.NDArray[np.int16]:
    """Walking tables as DAC codes: the plant issue's reference tables when available,
    else a hand-made walk (clamp square waves, shear ramps)."""
    try:
        from piezo_ilc.sim_bus.plant import load_actuator, reference_tables

        volts = reference_tables(load_actuator("default"), length)
    except ImportError:
        alpha = 2 * np.pi * np.arange(length) / length
        c1 = np.where(alpha < np.pi, 200.0, -200.0)
        ramp = 3e-7 / 3e-9 * (np.mod(alpha, np.pi) - np.pi / 2)
        s1 = np.where(alpha < np.pi, ramp, -ramp)
        volts = np.vstack([c1, -c1, s1, -s1])
    return np.rint(np.clip(volts, -250, 250) / 250.0 * 32767).astype(np.int16)


def virtual_rig(fd: bool, *, plant: object = None, node_id: int = 1,
                keep_truth: bool = False) -> Iterator[Rig]:
    channel = f"bus-test-{next(_channels)}"
    board_bus = can.Bus(interface="virtual", channel=channel)
    board = SimulatedBoard(board_bus, node_id, plant, fd=fd, keep_truth=keep_truth)
    board.start()
    transport = CanTransport.open(BusConfig(interface="virtual", channel=channel, fd=fd))
    try:
        with frozen_heap():
            yield Rig(f"virtual-{'fd' if fd else 'classic'}", transport, node_id, fd, board)
    finally:
        transport.close()
        board.stop()
        board_bus.shutdown()


open_virtual_rig = contextlib.contextmanager(virtual_rig)


def _read_lines(stream: object, lines: queue.Queue[str]) -> None:
    for line in stream:  # type: ignore[attr-defined]
        lines.put(line)


def remote_rig(fd: bool) -> Iterator[Rig]:
    from can_remote.server import RemoteServer

    port = free_tcp_port()
    server = RemoteServer("127.0.0.1", port, interface="virtual", channel=f"remote-{port}")
    server_thread = threading.Thread(target=server.serve_forever, daemon=True)
    server_thread.start()
    url = f"ws://127.0.0.1:{port}/"
    command = [sys.executable, "-m", "piezo_ilc.service.cli.main", "sim", "--interface", "remote",
               "--channel", url, "--node-id", "3", "--actuator", "default"]
    if fd:
        command.append("--fd")
    process = subprocess.Popen(command, cwd=REPO, stdout=subprocess.PIPE,
                               stderr=subprocess.STDOUT, text=True)
    lines: queue.Queue[str] = queue.Queue()
    threading.Thread(target=_read_lines, args=(process.stdout, lines), daemon=True).start()
    transport = None
    try:
        seen = []
        while True:
            try:
                line = lines.get(timeout=SIM_READY_TIMEOUT_S)
            except queue.Empty:
                pytest.fail(f"sim subprocess not ready: {seen}")
            seen.append(line)
            if line.startswith("sim board ready"):
                break
            if process.poll() is not None:
                pytest.fail(f"sim subprocess exited: {seen}")
        transport = CanTransport.open(BusConfig(interface="remote", channel=url, fd=fd))
        with frozen_heap():
            yield Rig(f"remote-{'fd' if fd else 'classic'}", transport, 3, fd, None)
    finally:
        if transport is not None:
            transport.close()
        process.terminate()
        try:
            process.wait(timeout=10)
        except subprocess.TimeoutExpired:
            process.kill()
            process.wait(timeout=10)
        server.shutdown()
        server.server_close()


def vcan_rig(fd: bool) -> Iterator[Rig]:
    board_bus = can.Bus(interface="socketcan", channel="vcan0", fd=fd)
    # the ideal plant keeps the board's tick cheap in the slow (unaccelerated) VM
    # long ticks and watchdog: the VM runs Python 10-30x slower than real time
    board = SimulatedBoard(board_bus, 5, lambda _seed: TableFollowingPlant(), fd=fd,
                           tick_s=0.05, watchdog_s=2.0, isotp_timeout_s=10.0,
                           real_time_factor=VM_REAL_TIME_FACTOR)
    board.start()
    # room for the frames that arrive while the slow VM is busy (FD: 1429 frames/s)
    transport = CanTransport.open(BusConfig(interface="socketcan", channel="vcan0", fd=fd,
                                            receive_buffer_bytes=4 << 20))
    try:
        with frozen_heap():
            yield Rig(f"vcan-{'fd' if fd else 'classic'}", transport, 5, fd, board, VM_TIMEOUTS)
    finally:
        transport.close()
        board.stop()
        board_bus.shutdown()


@pytest.fixture(
    params=[
        "virtual-classic",
        "virtual-fd",
        pytest.param("remote-classic", marks=pytest.mark.timeout(120)),
        pytest.param("vcan-fd", marks=[pytest.mark.vcan, pytest.mark.timeout(600)]),
        pytest.param("vcan-classic", marks=[pytest.mark.vcan, pytest.mark.timeout(600)]),
    ]
)
def rig(request: pytest.FixtureRequest) -> Iterator[Rig]:
    kind, framing = request.param.split("-")
    fd = framing == "fd"
    factory = {"virtual": virtual_rig, "remote": remote_rig, "vcan": vcan_rig}[kind]
    yield from factory(fd)


@pytest.fixture(params=["classic", "fd"])
def virtual(request: pytest.FixtureRequest) -> Iterator[Rig]:
    """Virtual bus, board with the ideal plant (fault tests stay independent of the
    physics plant) keeping the ground truth of its telemetry."""
    yield from virtual_rig(request.param == "fd", keep_truth=True,
                           plant=lambda _seed: TableFollowingPlant())
