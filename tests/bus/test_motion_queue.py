"""The board-timed motion queue (protocol v3): the pure rule, then the board over the bus."""

from __future__ import annotations

import asyncio
import math
import time

import can
import numpy as np
import pytest

from piezo_ilc.drivers.client import BoardClient
from piezo_ilc.drivers.errors import BoardProtocolMismatch
from piezo_ilc.drivers.motion_feed import TimedSegment
from piezo_ilc.drivers.protocol import codec
from piezo_ilc.drivers.protocol.constants import (
    QUEUE_STATUS_ID,
    RETIRED_SETPOINT_ID,
    SAMPLE_RATE_HZ,
    UPLOAD_RESULT_ID,
    BoardState,
    FaultFlag,
    HoldMode,
    SegmentRefusal,
    UploadStatus,
    frame_id,
)
from piezo_ilc.drivers.protocol.motion import MotionPlan, unwrap_start
from tests.bus.conftest import (
    open_virtual_rig,
    reference_codes,
    start_walking,
    wait_until,
)

IDEAL = None  # the default physics plant


async def enable_standing(board: BoardClient) -> None:
    """Reference tables in a bank, run alone, enabled; the board stands (READY)."""
    result = await board.upload_tables(reference_codes(256))
    await board.activate_bank(result.bank)
    await board.enable()
    await wait_until(lambda: board.status is not None and board.status.state is BoardState.READY)


# -- the pure rule ------------------------------------------------------------------------
def test_a_plan_is_continuous_and_integrates_exactly() -> None:
    plan = MotionPlan()
    assert plan.insert(100, 1000, 10.0, now_tick=0) is SegmentRefusal.NONE  # ramp 0 -> 10
    assert plan.insert(1100, 2000, 10.0, now_tick=0) is SegmentRefusal.NONE  # cruise
    assert plan.insert(3100, 1000, 0.0, now_tick=0) is SegmentRefusal.NONE  # brake
    f = plan.frequencies(0, 5000)
    assert f[:100].max() == 0.0 and f[-900:].max() == 0.0
    assert np.max(np.abs(np.diff(f))) <= 10.0 / 1000 + 1e-12  # no step anywhere
    cycles = float(np.sum(f)) / SAMPLE_RATE_HZ
    exact = 0.5 * 10 * 0.1 + 10 * 0.2 + 0.5 * 10 * 0.1
    assert cycles == pytest.approx(exact, abs=1e-12)
    assert plan.remaining_cycles(0) == pytest.approx(exact, abs=1e-12)


def test_a_segment_before_the_end_replaces_the_queue_from_its_start() -> None:
    plan = MotionPlan()
    plan.insert(0, 10_000, 10.0, now_tick=0)  # 0 -> 10 Hz over 1 s
    plan.insert(10_000, 10_000, 10.0, now_tick=0)
    assert plan.insert(5000, 100, 2.0, now_tick=1000) is SegmentRefusal.NONE
    assert len(plan) == 2 and plan.end_tick == 5100
    assert plan.frequency_at(5000) == pytest.approx(5.0)  # cut where it was
    assert plan.insert(4000, 10, 0.0, now_tick=4500) is SegmentRefusal.LATE


def test_the_queue_has_a_capacity_and_a_refusal_changes_nothing() -> None:
    plan = MotionPlan(capacity=3)
    for k in range(3):
        plan.insert(k * 10, 10, 1.0, now_tick=0)
    before = list(plan.segments)
    assert plan.insert(30, 10, 1.0, now_tick=0) is SegmentRefusal.QUEUE_FULL
    assert plan.segments == before


def test_a_controlled_stop_ramps_at_the_deceleration() -> None:
    plan = MotionPlan()
    plan.insert(0, 100_000, 20.0, now_tick=0)
    plan.stop_at(20_000, deceleration_hz_per_s=100.0)
    assert plan.end_hz == 0.0
    f = plan.frequencies(20_000, 4000)
    assert f[0] == pytest.approx(plan.frequency_at(20_000.5), abs=1e-9)
    assert np.all(np.diff(f) <= 0.0) and np.max(-np.diff(f)) <= 100.0 / SAMPLE_RATE_HZ + 1e-9


@pytest.mark.parametrize("now", [0, 5, 2**24 - 3, 2**30 + 17])
def test_start_times_unwrap_near_the_board_clock(now: int) -> None:
    for ahead in (0, 1, 2500, 2**23 - 1):
        assert unwrap_start((now + ahead) % 2**24, now) == now + ahead
    assert unwrap_start((now - 7) % 2**24, now) == now - 7  # late: refused by the board


# -- the simulated board over the virtual bus -----------------------------------------------
async def test_a_queued_motion_runs_on_the_board_clock_whatever_the_host_does() -> None:
    with open_virtual_rig(True, plant=IDEAL) as rig:
        sim = rig.board
        assert sim is not None
        async with BoardClient(rig.transport, rig.node_id, fd=True) as board:
            await enable_standing(board)  # enabled, standing
            alpha0 = sim.alpha_rad
            start = board.queue_motion([TimedSegment(0.1, 10.0), TimedSegment(0.3, 10.0),
                                        TimedSegment(0.1, 0.0)])
            # the host blocks its loop for longer than the whole motion: nothing changes
            time.sleep(0.8)  # noqa: ASYNC251 (the stall is the point)
            await wait_until(lambda: sim.board_time_s > start + 0.6 and not len(sim.plan))
            cycles = (sim.alpha_rad - alpha0) / (2 * math.pi)
            assert cycles == pytest.approx(0.5 + 3.0 + 0.5, abs=2e-3)
            assert sim.underruns == 0 and sim.segments_refused == 0
            assert FaultFlag.UNDERRUN not in sim.fault_flags


async def test_an_underrun_is_a_controlled_stop_at_the_deceleration() -> None:
    with open_virtual_rig(True, plant=IDEAL) as rig:
        sim = rig.board
        assert sim is not None
        config = codec.make_motion_config(50.0, 5.0)  # 10 Hz -> 0 in 0.2 s
        async with BoardClient(rig.transport, rig.node_id, fd=True,
                               motion_config=config) as board:
            await start_walking(board, 10.0)
            feeder = board._tasks[0]  # the host stalls: nothing tops the walk up
            feeder.cancel()
            with pytest.raises(asyncio.CancelledError):
                await feeder
            await wait_until(lambda: sim.underruns == 1 and sim.step_frequency_hz == 0.0)
            (_tick, cause), = sim.controlled_stops
            assert cause == "underrun"
            await wait_until(lambda: board.status is not None and board.status.queue is not None
                             and board.status.queue.underruns == 1)
            assert FaultFlag.UNDERRUN in board.status.fault_flags
            await wait_until(lambda: sim.state is BoardState.READY)  # the tick after the ramp
            assert FaultFlag.WATCHDOG not in sim.fault_flags


async def test_a_silent_host_stops_the_board_within_its_liveness_timeout() -> None:
    with open_virtual_rig(True, plant=IDEAL) as rig:
        sim = rig.board
        assert sim is not None
        config = codec.make_motion_config(100.0, 0.3)
        async with BoardClient(rig.transport, rig.node_id, fd=True,
                               motion_config=config) as board:
            await enable_standing(board)
            board.queue_motion([TimedSegment(0.05, 5.0), TimedSegment(5.0, 5.0),
                                TimedSegment(0.05, 0.0)])
            await wait_until(lambda: sim.step_frequency_hz == pytest.approx(5.0))
            feeder = board._tasks[0]  # no HOST_ALIVE any more
            feeder.cancel()
            with pytest.raises(asyncio.CancelledError):
                await feeder
            await wait_until(lambda: sim.watchdog_trips == 1 and sim.step_frequency_hz == 0.0)
            assert sim.last_watchdog_delay_s is not None
            # tripped at the first 10 ms tick past the timeout (loaded-machine slack)
            assert 0.3 < sim.last_watchdog_delay_s < 0.3 + 0.15
            assert sim.controlled_stops[-1][1] == "host timeout"
            assert FaultFlag.WATCHDOG in sim.fault_flags and sim.underruns == 0


async def test_late_and_unenabled_segments_are_refused_and_counted() -> None:
    with open_virtual_rig(True, plant=IDEAL) as rig:
        sim = rig.board
        assert sim is not None
        async with BoardClient(rig.transport, rig.node_id, fd=True) as board:
            await wait_until(lambda: board.board_time_now() > 0.1)
            board.queue_motion([TimedSegment(0.1, 1.0)])  # IDLE: not enabled
            await wait_until(lambda: sim.segments_refused == 1)
            assert sim.last_refusal is SegmentRefusal.NOT_ENABLED
            await enable_standing(board)
            late = round((sim.board_time_s - 0.5) * SAMPLE_RATE_HZ)
            rig.transport.send(can.Message(
                arbitration_id=frame_id(0x210, rig.node_id), is_extended_id=False,
                data=codec.encode_segment(codec.make_segment(late, 100, 1.0))))
            await wait_until(lambda: sim.segments_refused == 2)
            assert sim.last_refusal is SegmentRefusal.LATE
            assert FaultFlag.SEGMENT_REFUSED in sim.fault_flags
            await wait_until(lambda: board.status is not None and board.status.queue is not None
                             and board.status.queue.segments_refused == 2)
            assert board.status.queue.last_refusal is SegmentRefusal.LATE


async def test_the_retired_setpoint_frame_is_malformed_to_a_v3_board() -> None:
    with open_virtual_rig(False, plant=IDEAL) as rig:
        sim = rig.board
        assert sim is not None
        rig.transport.send(can.Message(arbitration_id=frame_id(RETIRED_SETPOINT_ID, 1),
                                       is_extended_id=False, data=bytes(5)))
        await wait_until(lambda: sim.malformed_frames == 1)
        assert sim.step_frequency_hz == 0.0


async def test_the_hold_tracks_and_lands_on_its_target_on_the_board() -> None:
    with open_virtual_rig(True, plant=IDEAL) as rig:
        sim = rig.board
        assert sim is not None
        async with BoardClient(rig.transport, rig.node_id, fd=True) as board:
            await enable_standing(board)
            await asyncio.sleep(0.2)
            start_counts = sim.position_counts
            # the reference walk moves about kappa = 0.3 um/rad; tell the board a wrong
            # scale by 2 % and a target 1000 counts off the plan: the hold corrects both
            counts_per_cycle = round(2 * math.pi * 3e-7 / (0.5e-6 / 4096) * 1.02)
            target = start_counts + 2 * counts_per_cycle + 1000
            board.set_hold(target, counts_per_cycle, mode=HoldMode.TRACK, gain_per_s=40,
                           max_correction_hz=2.0)
            board.queue_motion([TimedSegment(0.1, 5.0), TimedSegment(0.3, 5.0),
                                TimedSegment(0.1, 0.0)])
            await wait_until(lambda: not len(sim.plan) and abs(sim.position_counts - target) < 40,
                             limit_s=10.0)
            await asyncio.sleep(0.3)
            assert abs(sim.position_counts - target) < 40  # ~5 nm: held there
            await wait_until(lambda: board.status is not None and board.status.queue is not None
                             and board.status.queue.hold_mode is HoldMode.TRACK)


async def test_a_version_2_board_is_refused_with_a_clear_message() -> None:
    with open_virtual_rig(True, plant=IDEAL) as rig:
        sim = rig.board
        assert sim is not None
        send = sim._send

        def as_version_2(base: int, data: bytes, *, fd: bool = False) -> None:
            if base != QUEUE_STATUS_ID:  # a version-2 heartbeat has no QUEUE_STATUS
                send(base, data, fd=fd)

        sim._send = as_version_2  # type: ignore[method-assign]
        with pytest.raises(BoardProtocolMismatch, match="protocol version 2"):
            async with BoardClient(rig.transport, rig.node_id, fd=True):
                pass


async def test_a_transfer_whose_flow_control_comes_late_is_sent_again() -> None:
    from piezo_ilc.drivers.client import ClientTimeouts

    with open_virtual_rig(False, plant=IDEAL) as rig:
        sim = rig.board
        assert sim is not None
        await wait_until(lambda: sim._isotp is not None)
        assert sim._isotp is not None
        sim._isotp.first_frames_to_ignore = 1  # the first transfer gets no flow control
        timeouts = ClientTimeouts(isotp_s=0.3)
        async with BoardClient(rig.transport, rig.node_id, timeouts=timeouts) as board:
            result = await board.upload_tables(reference_codes(256))
            assert board.stats.upload_retries == 1
            assert sim.uploads_accepted == 1 and sim.banks[result.bank] is not None


async def test_a_late_verdict_of_a_cut_off_transfer_is_not_taken_for_the_retry() -> None:
    from piezo_ilc.drivers.client import ClientTimeouts

    with open_virtual_rig(False, plant=IDEAL) as rig:
        sim = rig.board
        assert sim is not None
        await wait_until(lambda: sim._isotp is not None)
        stack = sim._isotp
        assert stack is not None
        stack.first_frames_to_ignore = 2  # attempts 1 and 2 get no flow control
        timeouts = ClientTimeouts(isotp_s=0.3)
        async with BoardClient(rig.transport, rig.node_id, timeouts=timeouts) as board:
            upload = asyncio.create_task(board.upload_table(reference_codes(256), bank=1))
            await wait_until(lambda: stack.first_frames_to_ignore == 0)
            # attempt 2 waits for its flow control: now the first transfer's verdict comes
            # (a slow board answers a cut-off transfer this late)
            sim._send(UPLOAD_RESULT_ID, codec.encode_upload_result(
                codec.UploadResultFrame(UploadStatus.INCOMPLETE, 1, 256, 0)))
            result = await upload
            assert board.stats.stale_upload_results == 1
            assert board.stats.upload_retries == 2
            assert sim.uploads_accepted == 1 and sim.banks[result.bank] is not None
