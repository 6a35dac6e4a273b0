"""Recording all traffic with python-can's writers, replayable and decodable."""

from __future__ import annotations

from pathlib import Path

import can
import pytest

from piezo_ilc.drivers.bus import BusConfig, CanTransport
from piezo_ilc.drivers.client import BoardClient
from piezo_ilc.drivers.errors import ProtocolError
from piezo_ilc.drivers.protocol import codec
from piezo_ilc.drivers.protocol.constants import SETPOINT_ID, STATUS_ID, split_id
from piezo_ilc.sim_bus.board import SimulatedBoard
from piezo_ilc.sim_bus.board_plant import TableFollowingPlant
from tests.bus.conftest import reference_codes


@pytest.mark.parametrize("suffix", [".asc", ".blf"])
async def test_traffic_is_recorded_and_replays(tmp_path: Path, suffix: str) -> None:
    channel = f"record-{suffix}"
    board_bus = can.Bus(interface="virtual", channel=channel)
    board = SimulatedBoard(board_bus, 4, lambda _s: TableFollowingPlant())
    board.start()
    log = tmp_path / f"session{suffix}"
    transport = CanTransport.open(BusConfig(interface="virtual", channel=channel,
                                            log_path=log))
    try:
        async with BoardClient(transport, 4) as client:
            await client.upload_tables(reference_codes(256))
    finally:
        transport.close()
        board.stop()
        board_bus.shutdown()
    recorded = list(can.LogReader(str(log)))
    bases = {split_id(m.arbitration_id)[0] for m in recorded}
    assert SETPOINT_ID in bases and STATUS_ID in bases  # both directions are in the log
    assert sum(split_id(m.arbitration_id)[0] == 0x600 for m in recorded) >= 2048 // 7
    status = next(m for m in recorded if split_id(m.arbitration_id)[0] == STATUS_ID)
    assert codec.decode_status(status.data).state.name == "IDLE"
    # replay onto a bus, as can.player does
    replay_rx = can.Bus(interface="virtual", channel=f"replay-{suffix}")
    replay_tx = can.Bus(interface="virtual", channel=f"replay-{suffix}")
    try:
        for msg in list(can.LogReader(str(log)))[:50]:
            replay_tx.send(msg)
        assert all(replay_rx.recv(timeout=1.0) is not None for _ in range(50))
    finally:
        replay_rx.shutdown()
        replay_tx.shutdown()


def test_log_path_must_be_a_python_can_format(tmp_path: Path) -> None:
    with pytest.raises(ProtocolError):
        BusConfig(interface="virtual", channel="x", log_path=tmp_path / "trace.txt")
