"""Recording all traffic with python-can's writers: host frames at their send time and
marked Tx, timestamps in order, every format by suffix, rotation, replay with can.player,
and every frame (ISO-TP included) decoding with the all-nodes DBC."""

from __future__ import annotations

import asyncio
import itertools
import subprocess
import sys
import threading
import time
from importlib import resources
from pathlib import Path
from typing import Any

import can
import cantools
import pytest

from piezo_ilc.drivers.bus import BusConfig, CanTransport
from piezo_ilc.drivers.client import BoardClient
from piezo_ilc.drivers.errors import ProtocolError
from piezo_ilc.drivers.protocol.constants import (
    COMMAND_ID,
    HOST_ALIVE_ID,
    ISOTP_FD_HOST_TO_BOARD_ID,
    ISOTP_HOST_TO_BOARD_ID,
    SEGMENT_ID,
    SELECT_ID,
    STATUS_ID,
    split_id,
)
from piezo_ilc.drivers.protocol.dbc_nodes import NODES_DBC_NAME
from piezo_ilc.drivers.recording import BusRecorder
from piezo_ilc.sim_bus.board import SimulatedBoard
from piezo_ilc.sim_bus.board_plant import TableFollowingPlant
from tests.bus.conftest import REPO, start_walking
from tests.conftest import free_tcp_port

HOST_BASES = {COMMAND_ID, SELECT_ID, SEGMENT_ID, HOST_ALIVE_ID, ISOTP_HOST_TO_BOARD_ID,
              ISOTP_FD_HOST_TO_BOARD_ID}
# formats whose reader gives the direction back (CSV has no such column)
KEEPS_DIRECTION = {".blf", ".asc", ".log", ".trc", ".asc.gz", ".log.gz"}
NODES_DBC = resources.files("piezo_ilc.drivers.protocol").joinpath(NODES_DBC_NAME)


def _nodes_database() -> Any:
    return cantools.database.load_string(NODES_DBC.read_text(), database_format="dbc",
                                         strict=True)


async def _recorded_walk(path: Path, *, fd: bool, channel: str,
                         max_bytes: int | None = None) -> int:
    """A walk with a table upload, recorded by the host's transport; frames written."""
    board_bus = can.Bus(interface="virtual", channel=channel)
    board = SimulatedBoard(board_bus, 4, lambda _s: TableFollowingPlant(), fd=fd)
    board.start()
    transport = CanTransport.open(BusConfig(interface="virtual", channel=channel, fd=fd,
                                            log_path=path, log_max_bytes=max_bytes))
    recorder = transport.recorder
    assert recorder is not None
    try:
        async with BoardClient(transport, 4, fd=fd) as client:
            await start_walking(client)  # a table upload, a selection, a walk at 10 Hz
            await asyncio.sleep(0.3)
            await client.stop()
    finally:
        transport.close()
        board.stop()
        board_bus.shutdown()
    return recorder.frames_written


def _check_recording(frames: list[can.Message], suffix: str) -> None:
    assert frames
    stamps = [m.timestamp for m in frames]
    assert all(b >= a for a, b in itertools.pairwise(stamps)), "time went back"
    assert stamps[-1] - stamps[0] < 30.0  # the run's span, not the 1970 or log-start epoch
    bases = {split_id(m.arbitration_id)[0] for m in frames}
    assert SEGMENT_ID in bases and STATUS_ID in bases  # both directions are in the log
    assert bases & {ISOTP_HOST_TO_BOARD_ID, ISOTP_FD_HOST_TO_BOARD_ID}  # the upload
    if suffix in KEEPS_DIRECTION:
        for msg in frames:
            host = split_id(msg.arbitration_id)[0] in HOST_BASES
            assert msg.is_rx is not host, f"{msg} marked {'Rx' if msg.is_rx else 'Tx'}"
    nodes = _nodes_database()
    for msg in frames:  # strictly: known id, exact length
        nodes.get_message_by_frame_id(msg.arbitration_id).decode(
            bytes(msg.data), allow_truncated=False, allow_excess=False)


@pytest.mark.parametrize("suffix", [".blf", ".asc", ".log", ".trc", ".csv", ".asc.gz"])
async def test_a_recorded_walk_reads_back_in_order_with_directions(
    tmp_path: Path, suffix: str
) -> None:
    path = tmp_path / f"walk{suffix}"
    written = await _recorded_walk(path, fd=False, channel=f"record{suffix}")
    frames = list(can.LogReader(str(path)))
    assert len(frames) == written
    _check_recording(frames, suffix)


async def test_an_fd_recording_decodes_every_frame(tmp_path: Path) -> None:
    path = tmp_path / "walk-fd.blf"
    await _recorded_walk(path, fd=True, channel="record-fd")
    frames = list(can.LogReader(str(path)))
    assert any(m.is_fd and len(m.data) == 64 for m in frames)
    _check_recording(frames, ".blf")


async def test_candump_format_decodes_line_by_line_with_the_cantools_command(
    tmp_path: Path
) -> None:
    # python-can's .log is candump -L's format: what `candump -L can0 | cantools decode` reads
    path = tmp_path / "walk.log"
    written = await _recorded_walk(path, fd=False, channel="record-cantools")
    decoded = await asyncio.to_thread(
        subprocess.run,
        [sys.executable, "-m", "cantools", "decode", "--single-line", str(NODES_DBC)],
        input=path.read_text(), capture_output=True, text=True, timeout=120, check=True)
    lines = decoded.stdout.splitlines()
    assert len(lines) == written
    bad = [line for line in lines if " :: " not in line or "Unknown" in line
           or "Wrong data size" in line or "expected multiplexer" in line]
    assert bad == []


async def test_rotation_by_size_keeps_every_frame(tmp_path: Path) -> None:
    path = tmp_path / "walk.asc"
    written = await _recorded_walk(path, fd=False, channel="record-rotate", max_bytes=15_000)
    files = sorted(tmp_path.glob("walk*.asc"))  # noqa: ASYNC240 (a test's own tmp dir)
    assert len(files) >= 3, files
    assert sum(len(list(can.LogReader(str(f)))) for f in files) == written


async def test_can_player_replays_a_recording(tmp_path: Path) -> None:
    from can_remote.server import RemoteServer

    path = tmp_path / "walk.log"
    await _recorded_walk(path, fd=False, channel="record-replay")
    expected = len(list(can.LogReader(str(path))))
    port = free_tcp_port()
    server = RemoteServer("127.0.0.1", port, interface="virtual", channel=f"replay-{port}")
    thread = threading.Thread(target=server.serve_forever, daemon=True)
    thread.start()
    url = f"ws://127.0.0.1:{port}/"
    receiver = can.Bus(interface="remote", channel=url)
    try:
        player = await asyncio.to_thread(
            subprocess.run,
            [sys.executable, "-m", "can.player", "-i", "remote", "-c", url,
             "--ignore-timestamps", str(path)],
            cwd=REPO, capture_output=True, text=True, timeout=120)
        assert player.returncode == 0, player.stderr
        received = 0
        deadline = time.monotonic() + 30.0
        while received < expected and time.monotonic() < deadline:
            if await asyncio.to_thread(receiver.recv, 1.0) is not None:
                received += 1
        assert received == expected
    finally:
        receiver.shutdown()
        server.shutdown()
        server.server_close()


def test_the_recorder_writes_in_time_order_whatever_the_arrival_order(tmp_path: Path) -> None:
    path = tmp_path / "order.log"
    recorder = BusRecorder(path)
    now = time.time()
    # a sender stamps its frame before a received frame that the notifier delivers late
    recorder.record(can.Message(timestamp=now + 0.002, arbitration_id=0x201, is_rx=False,
                                is_extended_id=False, data=bytes(5)))
    recorder.record(can.Message(timestamp=now + 0.001, arbitration_id=0x301,
                                is_extended_id=False, data=bytes(8)))
    time.sleep(0.7)  # both leave the reorder window: written in time order
    recorder.record(can.Message(timestamp=now, arbitration_id=0x311,
                                is_extended_id=False, data=bytes(8)))  # later than the window
    recorder.close()
    frames = list(can.LogReader(str(path)))
    assert [m.arbitration_id for m in frames] == [0x301, 0x201, 0x311]
    assert [m.is_rx for m in frames] == [True, False, True]
    assert frames[2].timestamp == pytest.approx(frames[1].timestamp)  # written at the last time
    assert recorder.late_frames == 1 and recorder.frames_written == 3


def test_bus_config_refuses_what_it_cannot_do(tmp_path: Path) -> None:
    for bad in ("trace.txt", "trace", "trace.blf.gz", "trace.db"):
        with pytest.raises(ProtocolError, match="must end in"):
            BusConfig(interface="virtual", channel="x", log_path=tmp_path / bad)
    with pytest.raises(ProtocolError, match="rotation"):
        BusConfig(interface="virtual", channel="x", log_path=tmp_path / "a.trc",
                  log_max_bytes=1000)
    with pytest.raises(ProtocolError, match="positive"):
        BusConfig(interface="virtual", channel="x", log_path=tmp_path / "a.asc", log_max_bytes=0)
    with pytest.raises(ProtocolError, match="without a log_path"):
        BusConfig(interface="virtual", channel="x", log_max_bytes=1000)
    with pytest.raises(ProtocolError, match="repeat"):
        BusConfig(interface="virtual", channel="x", options={"fd": True})
    with pytest.raises(ProtocolError, match="socketcan"):
        BusConfig(interface="virtual", channel="x", receive_buffer_bytes=1 << 20)
    with pytest.raises(ProtocolError, match="positive"):
        BusConfig(interface="socketcan", channel="can0", receive_buffer_bytes=-1)


def test_bus_options_reach_the_back_end() -> None:
    config = BusConfig(interface="virtual", channel="options", options={
        "preserve_timestamps": True})
    with CanTransport.open(config) as transport:
        assert transport.bus.preserve_timestamps is True  # type: ignore[attr-defined]


@pytest.mark.parametrize("suffix", [".blf", ".asc"])
def test_a_bus_named_with_digits_is_recorded_on_the_files_one_channel(
        tmp_path: Path, suffix: str) -> None:
    # python-can reads a channel number out of the name ("…-1cf94466" -> 94466, beyond
    # BLF's 16 bits): every frame of a recording goes in on its one channel instead
    path = tmp_path / f"named{suffix}"
    recorder = BusRecorder(path)
    for k in range(3):
        recorder.record(can.Message(timestamp=1.7e9 + k, arbitration_id=0x411, is_fd=True,
                                 data=bytes(64), channel="daemon-test-1cf94466"))
    recorder.close()
    assert recorder.write_errors == 0
    frames = list(can.LogReader(str(path)))
    assert [f.arbitration_id for f in frames] == [0x411] * 3
