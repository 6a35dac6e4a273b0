"""Fault behaviour on the in-process virtual bus, one fault per test."""

from __future__ import annotations

import asyncio
import math
import zlib

import can
import numpy as np
import pytest

from piezo_ilc.drivers.client import BoardClient, ClientState
from piezo_ilc.drivers.errors import (
    BoardLost,
    BoardReset,
    BoardTimeout,
    BusError,
    BusOff,
    CommandNacked,
    UploadRejected,
)
from piezo_ilc.drivers.protocol.constants import (
    ALPHA_SCALE_RAD,
    COMMAND_ID,
    STATUS_ID,
    BoardState,
    CommandResult,
    FaultFlag,
    UploadStatus,
)
from piezo_ilc.drivers.protocol.tables import HEADER_SIZE, encode_transfer
from piezo_ilc.drivers.stream import TelemetryBatch
from piezo_ilc.sim_bus.board_plant import TableFollowingPlant
from tests.bus.conftest import (
    SETTLE_TIMEOUT_S,
    Rig,
    open_virtual_rig,
    reference_codes,
    start_walking,
    wait_until,
)


def IDEAL(_seed: int) -> TableFollowingPlant:
    return TableFollowingPlant()


async def _collect(board: BoardClient, board_seconds: float) -> list[TelemetryBatch]:
    batches: list[TelemetryBatch] = []
    sub = board.telemetry()
    try:
        async for batch in sub:
            batches.append(batch)
            if batch.time_s[-1] - batches[0].time_s[0] >= board_seconds:
                break
    finally:
        sub.close()
    return batches


@pytest.mark.parametrize("drop_fraction", [0.01, 0.10])
async def test_dropped_telemetry_is_counted_and_nothing_is_misassigned(
    virtual: Rig, drop_fraction: float
) -> None:
    sim = virtual.board
    assert sim is not None
    async with BoardClient(virtual.transport, virtual.node_id, fd=virtual.fd) as board:
        await start_walking(board)
        await _collect(board, 0.05)  # the host has seen telemetry before losses start
        sim.telemetry_drop_fraction = drop_fraction
        batches = await _collect(board, 1.0)
        sim.telemetry_drop_fraction = 0.0
        batches += await _collect(board, 0.1)  # a delivered sample after the last loss
        lost_reported = board.stats.samples_lost
    assert sim.telemetry_samples_dropped > 0
    assert lost_reported == sim.telemetry_samples_dropped
    assert sum(b.lost for b in batches) <= lost_reported
    seq = np.concatenate([b.seq for b in batches])
    truth_seq, truth_alpha, truth_counts = sim.truth_arrays()
    index = np.searchsorted(truth_seq, seq)
    assert np.array_equal(truth_seq[index], seq)  # every received sample really existed
    np.testing.assert_allclose(np.concatenate([b.alpha_rad for b in batches]),
                               truth_alpha[index] * ALPHA_SCALE_RAD, rtol=0, atol=1e-9)
    assert np.array_equal(np.concatenate([b.counts for b in batches]), truth_counts[index])


async def test_corrupted_transfer_is_rejected_and_old_bank_stays_active() -> None:
    with open_virtual_rig(False, plant=IDEAL) as rig:
        async with BoardClient(rig.transport, rig.node_id) as board:
            bank = await start_walking(board)
            assert board.status is not None
            crc_before = board.status.selection_crc
            other = board.free_banks()[0]
            payload = bytearray(encode_transfer(reference_codes(256) // 2, other))
            payload[100] ^= 0x40  # a bit error in the data, after the CRC was computed
            with pytest.raises(UploadRejected) as info:
                await board.upload_transfer(bytes(payload))
            assert info.value.status is UploadStatus.CRC_MISMATCH
            # the verdict carries the CRC the board computed over what it received
            assert info.value.board_crc == zlib.crc32(bytes(payload[HEADER_SIZE:]))
            await asyncio.sleep(0.1)
            status = board.status
            assert status.selection == (bank, bank) and status.selection_crc == crc_before
            assert status.banks_valid[other] is False
            assert status.state is BoardState.WALKING


async def test_board_reset_during_upload_fails_the_upload_and_a_retry_succeeds() -> None:
    with open_virtual_rig(False, plant=IDEAL) as rig:
        sim = rig.board
        assert sim is not None
        async with BoardClient(rig.transport, rig.node_id) as board:
            await board.clear_fault()  # clears POWER_ON, so the restart is visible
            # ... once a heartbeat has shown it cleared (a young board's clock cannot go
            # back far enough to show a restart)
            await wait_until(lambda: board.status is not None
                             and FaultFlag.POWER_ON not in board.status.fault_flags)
            codes = reference_codes(4096)  # 4685 classic frames
            start = board.isotp_frames_sent
            upload = asyncio.create_task(board.upload_tables(codes))
            await wait_until(lambda: board.isotp_frames_sent - start > 200)
            sim.reset()
            with pytest.raises((BoardReset, BoardTimeout)):
                await upload
            await wait_until(lambda: board.status is not None
                         and FaultFlag.POWER_ON in board.status.fault_flags)
            assert board.status.banks_valid == (False, False, False)
            assert board.status.state is BoardState.IDLE
            result = await board.upload_tables(codes)
            assert result.bank == 1 and sim.uploads_accepted == 1


async def test_bus_off_is_reported_as_bus_off() -> None:
    with open_virtual_rig(False, plant=IDEAL) as rig:
        async with BoardClient(rig.transport, rig.node_id) as board:
            injector = can.Bus(interface="virtual", channel=_channel_of(rig))
            sub = board.telemetry()
            try:
                await sub.__anext__()
                injector.send(can.Message(is_error_frame=True, arbitration_id=0x40,
                                          is_extended_id=False, data=bytes(8)))
                with pytest.raises(BusOff):
                    async with asyncio.timeout(SETTLE_TIMEOUT_S):
                        async for _ in sub:
                            pass
            finally:
                sub.close()
                injector.shutdown()
            assert board.stats.bus_errors == 1
            assert rig.transport.error_frames == 1


def _channel_of(rig: Rig) -> str:
    channel: str = rig.transport.bus.channel_id  # virtual bus: the channel name
    return channel


async def test_send_failure_is_reported_as_bus_error() -> None:
    with open_virtual_rig(False, plant=IDEAL) as rig:
        async with BoardClient(rig.transport, rig.node_id) as board:
            rig.transport.bus.shutdown()  # the interface goes away under the client
            with pytest.raises(BusError):
                await board.enable()


async def test_silent_board_raises_board_lost_and_recovers() -> None:
    with open_virtual_rig(False, plant=IDEAL) as rig:
        sim = rig.board
        assert sim is not None
        async with BoardClient(rig.transport, rig.node_id) as board:
            updates = board.status_updates()
            sim.silent = True
            with pytest.raises(BoardLost):
                async with asyncio.timeout(SETTLE_TIMEOUT_S):
                    async for _ in updates:
                        pass
            assert board.state is ClientState.LOST
            with pytest.raises(BoardLost):
                await board.enable()
            sim.silent = False
            await wait_until(lambda: board.state is ClientState.CONNECTED)
            await board.zero_position()


async def test_board_refusals_surface_as_specific_errors() -> None:
    with open_virtual_rig(True, plant=IDEAL) as rig:
        sim = rig.board
        assert sim is not None
        async with BoardClient(rig.transport, rig.node_id, fd=True) as board:
            with pytest.raises(CommandNacked) as nack:
                await board.enable()  # never enables without a verified table
            assert nack.value.reason is CommandResult.NO_TABLE
            with pytest.raises(CommandNacked):
                await board.activate_bank(1)
            sim.reject_uploads = UploadStatus.BUSY
            with pytest.raises(UploadRejected) as rejected:
                await board.upload_tables(reference_codes(256))
            assert rejected.value.status is UploadStatus.BUSY
            sim.reject_uploads = None
            await board.upload_tables(reference_codes(256))
            await board.activate_bank(1)
            await board.enable()
            with pytest.raises(UploadRejected) as active:
                await board.upload_tables(reference_codes(256), bank=1)
            assert active.value.status is UploadStatus.BANK_ACTIVE
            await board.estop()
            # the heartbeat that shows the latch fails what is pending with BoardEStopped:
            # once it is seen, the board's own answer to enable is FAULT_ACTIVE
            await wait_until(lambda: board.estopped)
            assert board.status is not None
            with pytest.raises(CommandNacked) as fault:
                await board.enable()
            assert fault.value.reason is CommandResult.FAULT_ACTIVE
            await board.clear_fault()
            await wait_until(lambda: not board.estopped)
            await board.enable()


async def test_malformed_frames_are_counted_and_ignored_on_both_sides() -> None:
    with open_virtual_rig(False, plant=IDEAL) as rig:
        sim = rig.board
        assert sim is not None
        async with BoardClient(rig.transport, rig.node_id) as board:
            injector = can.Bus(interface="virtual", channel=_channel_of(rig))
            try:
                injector.send(can.Message(arbitration_id=COMMAND_ID | rig.node_id,
                                          data=b"\x01", is_extended_id=False))
                injector.send(can.Message(arbitration_id=STATUS_ID | rig.node_id,
                                          data=b"\xff\xff\xff", is_extended_id=False))
                await wait_until(lambda: sim.malformed_frames == 1
                             and board.stats.malformed_frames >= 1)
                await wait_until(lambda: board.status is not None
                             and board.status.malformed_frames == 1
                             and FaultFlag.MALFORMED_FRAME in board.status.fault_flags)
                await board.zero_position()  # still talking
            finally:
                injector.shutdown()


async def test_bank_switch_waits_for_the_cycle_boundary_while_walking() -> None:
    with open_virtual_rig(True, plant=IDEAL) as rig:
        sim = rig.board
        assert sim is not None
        async with BoardClient(rig.transport, rig.node_id, fd=True) as board:
            bank = await start_walking(board, hz=5.0)
            new = (await board.upload_tables(reference_codes(256))).bank  # a free bank
            assert new != bank
            await board.activate_bank(new)
            assert board.status is not None and board.status.selection == (new, new)
            switched, alpha, _token = sim.bank_switches[-1]
            assert switched == (new, new)
            # the new tables took over at the first sample past a multiple of 2π
            step = 2 * math.pi * 5.0 / 10_000
            assert math.fmod(alpha, 2 * math.pi) <= step + 1e-9


async def test_bad_arguments_are_refused_before_anything_is_sent() -> None:
    with open_virtual_rig(False, plant=IDEAL) as rig:
        async with BoardClient(rig.transport, rig.node_id) as board:
            sent = board.motion_stats.segments_sent
            for bad in (float("nan"), float("inf"), 1e6):
                with pytest.raises(ValueError):
                    board.set_step_frequency(bad)
            assert board.step_frequency_hz == 0.0
            with pytest.raises(ValueError):
                await board.upload_tables(np.zeros((4, 1000), dtype=np.int16))
            with pytest.raises(ValueError):
                await board.activate_bank(3)
            assert board.isotp_frames_sent == 0
            assert board.motion_stats.segments_sent == sent  # nothing was queued


async def test_connect_to_an_absent_board_times_out() -> None:
    from piezo_ilc.drivers.errors import NotConnected

    with open_virtual_rig(False, plant=IDEAL) as rig:
        board = BoardClient(rig.transport, 7)  # nobody answers as node 7
        with pytest.raises(BoardTimeout):
            await board.connect()
        assert board.state is ClientState.CLOSED
        with pytest.raises(NotConnected):
            await board.enable()
        await board.close()  # idempotent
