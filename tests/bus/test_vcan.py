"""On a real SocketCAN bus (vcan0, see ../shared/vcan-vm.md): candump | cantools decode of
a walk, the kernel's ISO-TP sending a version-2 table transfer, the socket receive buffer."""

from __future__ import annotations

import asyncio
import shutil
import signal
import socket
import struct
import subprocess
import sys
import time
from importlib import resources

import can
import pytest

from piezo_ilc.drivers.bus import BusConfig, CanTransport
from piezo_ilc.drivers.client import BoardClient
from piezo_ilc.drivers.protocol.constants import frame_id, isotp_ids
from piezo_ilc.drivers.protocol.dbc_nodes import NODES_DBC_NAME
from piezo_ilc.drivers.protocol.tables import encode_transfer, table_crc32
from piezo_ilc.sim_bus.board import SimulatedBoard
from piezo_ilc.sim_bus.board_plant import TableFollowingPlant
from tests.bus.conftest import (
    VM_REAL_TIME_FACTOR,
    VM_TIMEOUTS,
    reference_codes,
    until_walking,
)

pytestmark = [pytest.mark.vcan, pytest.mark.timeout(600)]
NODE = 6
NODES_DBC = resources.files("piezo_ilc.drivers.protocol").joinpath(NODES_DBC_NAME)
# linux/can/isotp.h: SOL_CAN_ISOTP = SOL_CAN_BASE (100) + CAN_ISOTP (6); CAN_ISOTP_LL_OPTS
SOL_CAN_ISOTP = 106
CAN_ISOTP_LL_OPTS = 5
CANFD_MTU = 72
# big enough for seconds of FD telemetry in the slow VM (the kernel doubles it)
RECEIVE_BUFFER_BYTES = 4 << 20


def _board(fd: bool) -> tuple[can.BusABC, SimulatedBoard]:
    bus = can.Bus(interface="socketcan", channel="vcan0", fd=fd)
    # the VM runs Python 10-30x slower than real time: long ticks, watchdog, ISO-TP timeout
    sim = SimulatedBoard(bus, NODE, lambda _seed: TableFollowingPlant(), fd=fd, tick_s=0.05,
                         watchdog_s=2.0, isotp_timeout_s=10.0,
                         real_time_factor=VM_REAL_TIME_FACTOR)
    sim.start()
    return bus, sim


@pytest.mark.parametrize("fd", [False, True], ids=["classic", "fd"])
async def test_candump_of_a_walk_decodes_every_line_with_cantools(fd: bool) -> None:
    if shutil.which("candump") is None:
        pytest.fail("candump missing: apt-get install can-utils (it then exists in the VM too)")
    # -r: candump's socket holds seconds of traffic (the default 208 KiB, a few hundred
    # frames, overflows while the slow VM runs the walk); -d: it says when it dropped some
    dump = subprocess.Popen(  # noqa: ASYNC220 (runs beside the walk, ended below)
        ["candump", "-L", "-d", "-r", str(RECEIVE_BUFFER_BYTES), "vcan0"],
        stdout=subprocess.PIPE, text=True)
    bus, sim = _board(fd)
    config = BusConfig(interface="socketcan", channel="vcan0", fd=fd,
                       receive_buffer_bytes=RECEIVE_BUFFER_BYTES)
    try:
        with CanTransport.open(config) as transport:
            async with BoardClient(transport, NODE, fd=fd, timeouts=VM_TIMEOUTS) as board:
                result = await board.upload_table(reference_codes(256), bank=2, knot_hz=10.0)
                await board.select_banks(result.bank, result.bank)
                await board.enable()
                board.set_step_frequency(10.0)
                await until_walking(board)
                await asyncio.sleep(1.0)
                await board.stop()
    finally:
        sim.stop()
        bus.shutdown()
        await asyncio.sleep(0.5)  # candump prints what is still in its socket
        dump.send_signal(signal.SIGINT)
        output, _ = await asyncio.to_thread(dump.communicate, timeout=60)
    drops = [line for line in output.splitlines() if line.startswith("DROPCOUNT")]
    assert drops == [], f"candump's socket dropped frames (the dump is incomplete): {drops}"
    lines = output
    result = await asyncio.to_thread(
        subprocess.run,
        [sys.executable, "-m", "cantools", "decode", "--single-line", str(NODES_DBC)],
        input=lines, capture_output=True, text=True, timeout=300, check=True)
    decoded = result.stdout.splitlines()
    assert len(decoded) == len(lines.splitlines()) > 100
    bad = [line for line in decoded if " :: " not in line or "Unknown" in line
           or "Wrong data size" in line or "expected multiplexer" in line]
    assert bad == [], bad[:5]
    kinds = {line.split(" :: ")[1].split("(")[0] for line in decoded}
    isotp = "ISOTP_HOST_FD" if fd else "ISOTP_HOST"
    assert {f"{isotp}_N{NODE}", f"STATUS_N{NODE}", f"BANK_STATUS_N{NODE}",
            f"SEGMENT_N{NODE}"} <= kinds


@pytest.mark.parametrize("fd", [False, True], ids=["classic", "fd"])
def test_the_kernel_isotp_sends_a_version_2_transfer_the_board_accepts(fd: bool) -> None:
    host_to_board, board_to_host = isotp_ids(fd=fd)
    codes = reference_codes(256)
    payload = encode_transfer(codes, 1, knot_hz=7.5)
    loaded = subprocess.run(["modprobe", "can-isotp"], capture_output=True, text=True)
    assert loaded.returncode == 0, f"the kernel's ISO-TP module: {loaded.stderr}"
    bus, sim = _board(fd)
    try:
        with socket.socket(socket.AF_CAN, socket.SOCK_DGRAM, socket.CAN_ISOTP) as sock:
            if fd:
                sock.setsockopt(SOL_CAN_ISOTP, CAN_ISOTP_LL_OPTS,
                                struct.pack("BBB", CANFD_MTU, 64, 0))
            sock.bind(("vcan0", frame_id(board_to_host, NODE), frame_id(host_to_board, NODE)))
            sock.send(payload)
            deadline = time.monotonic() + 120.0
            while sim.uploads_accepted == 0 and time.monotonic() < deadline:
                time.sleep(0.1)
    finally:
        sim.stop()
        bus.shutdown()
    stored = sim.banks[1]
    assert stored is not None and sim.uploads_rejected == 0
    assert stored.content.crc32 == table_crc32(codes)
    assert stored.content.knot_hz == pytest.approx(7.5)


def test_the_socket_receive_buffer_is_set() -> None:
    config = BusConfig(interface="socketcan", channel="vcan0", fd=True,
                       receive_buffer_bytes=RECEIVE_BUFFER_BYTES)
    with CanTransport.open(config) as transport:
        sock = transport.bus.socket  # type: ignore[attr-defined]
        # root in the VM: SO_RCVBUFFORCE passes net.core.rmem_max; the kernel doubles it
        assert sock.getsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF) >= 2 * RECEIVE_BUFFER_BYTES
