"""Upload -> activate -> enable -> stream f_alpha -> telemetry, on every bus of the rig."""

from __future__ import annotations

import numpy as np
import pytest

from piezo_ilc.drivers.client import BoardClient
from piezo_ilc.drivers.protocol.constants import (
    ALPHA_SCALE_RAD,
    ALPHA_UNITS_PER_CYCLE,
    TELEMETRY_CLASSIC_DECIMATION,
)
from piezo_ilc.drivers.protocol.tables import table_crc32
from piezo_ilc.drivers.stream import TelemetryBatch
from piezo_ilc.sim_bus.board_plant import TableFollowingPlant
from tests.bus.conftest import Rig, open_virtual_rig, reference_codes, until_walking

KAPPA_M_PER_RAD = 3e-7
METRES_PER_COUNT = 0.5e-6 / 4096
STEP_FREQUENCY_HZ = 10.0


async def _collect(board: BoardClient, board_seconds: float) -> list[TelemetryBatch]:
    batches: list[TelemetryBatch] = []
    start: float | None = None
    sub = board.telemetry()
    try:
        async for batch in sub:
            batches.append(batch)
            start = batch.time_s[0] if start is None else start
            if batch.time_s[-1] - start >= board_seconds:
                break
    finally:
        sub.close()
    return batches


async def test_walk_on_bus(rig: Rig) -> None:
    slow_vm = rig.name.startswith("vcan")  # the vcan VM runs Python 10-30x slower
    codes = reference_codes(256 if slow_vm else 1024)
    # a lead of a second: this test is about the bus and the protocol, not about host
    # stalls (the remote bus runs on a loaded 2-core machine); the VM's board keeps 1/20 of
    # real time, so a quarter of its seconds is 5 s of the host's
    async with BoardClient(rig.transport, rig.node_id, fd=rig.fd,
                           lead_s=0.25 if slow_vm else 1.0, timeouts=rig.timeouts) as board:
        assert board.status is not None and board.status.banks_valid == (False, False, False)
        result = await board.upload_tables(codes)
        assert (result.bank, result.crc32) == (1, table_crc32(codes))
        assert result.frames_sent > codes.nbytes // 64
        await board.activate_bank(result.bank)
        assert board.status.selection == (1, 1) and board.status.selection_crc == result.crc32
        await board.zero_position()
        await board.enable()
        board.set_step_frequency(STEP_FREQUENCY_HZ)
        await until_walking(board)
        batches = await _collect(board, 0.2 if slow_vm else 1.0)
        await board.stop()
        await board.disable()
        stats = board.stats
    if rig.board is not None:  # the board stopped on its own: the host was late
        assert rig.board.watchdog_trips == 0 and rig.board.underruns == 0, (
            f"board stopped itself: host silent {rig.board.last_watchdog_delay_s} s, "
            f"{rig.board.underruns} underruns")
    seq = np.concatenate([b.seq for b in batches])
    time_s = np.concatenate([b.time_s for b in batches])
    alpha = np.concatenate([b.alpha_rad for b in batches])
    position = np.concatenate([b.counts for b in batches]) * METRES_PER_COUNT
    assert np.all(np.diff(seq) > 0) and np.all(np.diff(alpha) > 0)
    # alpha advances at the commanded rate (board clock: exact up to the 2^-16 quantum)
    rate = np.polyfit(time_s, alpha, 1)[0]
    np.testing.assert_allclose(rate, 2 * np.pi * STEP_FREQUENCY_HZ, rtol=1e-3)
    # the position follows the tables: one step size κ per radian, within the plant's
    # disturbances (a few percent)
    slope = np.polyfit(alpha, position, 1)[0]
    np.testing.assert_allclose(slope, KAPPA_M_PER_RAD, rtol=0.1)
    assert stats.malformed_frames == 0
    if rig.name.startswith("virtual"):
        assert stats.samples_lost == 0
        assert len(seq) >= (10_000 if rig.fd else 1_000)


@pytest.mark.parametrize("node_ids", [(2, 9)])
async def test_two_boards_share_one_transport(node_ids: tuple[int, int]) -> None:
    import can

    from piezo_ilc.drivers.bus import BusConfig, CanTransport
    from piezo_ilc.sim_bus.board import SimulatedBoard
    from piezo_ilc.sim_bus.board_plant import TableFollowingPlant

    buses = [can.Bus(interface="virtual", channel="shared-two") for _ in node_ids]
    boards = [SimulatedBoard(bus, node, lambda _s: TableFollowingPlant())
              for bus, node in zip(buses, node_ids, strict=True)]
    for sim in boards:
        sim.start()
    transport = CanTransport.open(BusConfig(interface="virtual", channel="shared-two"))
    try:
        async with BoardClient(transport, node_ids[0]) as first, \
                BoardClient(transport, node_ids[1]) as second:
            await first.upload_tables(reference_codes(256))
            await first.activate_bank(1)
            assert first.status is not None and first.status.banks_valid == (False, True, False)
            assert second.status is not None and second.status.banks_valid == (False,) * 3
            assert boards[1].uploads_accepted == 0 and boards[0].uploads_accepted == 1
    finally:
        transport.close()
        for sim, bus in zip(boards, buses, strict=True):
            sim.stop()
            bus.shutdown()


async def test_board_on_a_transport_shares_its_notifier() -> None:
    import can

    from piezo_ilc.drivers.bus import BusConfig, CanTransport
    from piezo_ilc.sim_bus.board import SimulatedBoard
    from piezo_ilc.sim_bus.board_plant import TableFollowingPlant

    board_side = CanTransport(can.Bus(interface="virtual", channel="on-transport"),
                              owns_bus=True)
    sim = SimulatedBoard(board_side, 0, lambda _s: TableFollowingPlant(), fd=True)
    sim.start()
    host = CanTransport.open(BusConfig(interface="virtual", channel="on-transport", fd=True))
    try:
        async with BoardClient(host, 0, fd=True) as board:
            result = await board.upload_tables(reference_codes(512))
            assert result.table_length == 512 and sim.uploads_accepted == 1
    finally:
        host.close()
        sim.stop()
        board_side.close()


@pytest.mark.timeout(60)
async def test_classic_telemetry_is_dithered_at_a_frequency_dividing_1khz() -> None:
    # 10 Hz divides the 1 kHz classic frame rate: every 10th sample would give the same 100
    # angles every cycle (fewer than the 202 basis functions of M = 100). One sample at a
    # dithered offset in each block of ten gives new angles every cycle.
    with open_virtual_rig(False, keep_truth=True,
                          plant=lambda _seed: TableFollowingPlant()) as rig:
        sim = rig.board
        assert sim is not None
        async with BoardClient(rig.transport, rig.node_id, fd=False) as board:
            result = await board.upload_tables(reference_codes(256))
            await board.activate_bank(result.bank)
            await board.enable()
            board.set_step_frequency(STEP_FREQUENCY_HZ)
            await until_walking(board)
            batches = await _collect(board, 2.0)
            await board.stop()
            await board.disable()
            stats = board.stats
    seq = np.concatenate([b.seq for b in batches])
    alpha = np.concatenate([b.alpha_rad for b in batches])
    counts = np.concatenate([b.counts for b in batches])
    # every received sample is the board's sample at its index (placed at its true time)
    truth_seq, truth_alpha, truth_counts = sim.truth_arrays()
    index = np.searchsorted(truth_seq, seq)
    assert np.array_equal(truth_seq[index], seq)
    assert np.array_equal(np.rint(alpha / ALPHA_SCALE_RAD).astype(np.int64), truth_alpha[index])
    assert np.array_equal(counts, truth_counts[index])
    # one sample from each block of ten, none lost on the virtual bus
    blocks = seq // TELEMETRY_CLASSIC_DECIMATION
    assert np.all(np.diff(blocks) == 1)
    assert stats.samples_lost == 0 and sum(b.lost for b in batches) == 0
    assert np.any(seq % TELEMETRY_CLASSIC_DECIMATION != 0)
    # Distinct angles in the protocol's quantum (2^16 per cycle). At exactly 10 Hz the
    # board's own 10 kHz grid holds only 1000 angles per cycle, so 1000 is the ceiling;
    # 20 cycles of random offsets reach about 1000·(1 − 0.9^20) ≈ 880 of them.
    angles = np.rint(alpha / ALPHA_SCALE_RAD).astype(np.int64) % ALPHA_UNITS_PER_CYCLE
    distinct = np.unique(angles).size
    print(f"classic 10 Hz, {seq.size} samples over 2 s: {distinct} distinct angles")
    assert distinct > 800  # four times the 202 basis functions of M = 100
