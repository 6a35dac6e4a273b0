"""Operation on the simulated board over the bus: moves, holds, jogs, limits, faults, and
learning while walking (the long acceptance runs are in test_operation_acceptance.py)."""

from __future__ import annotations

import asyncio
import math
from pathlib import Path

import numpy as np
import pytest

from piezo_ilc.drivers.protocol.constants import METRES_PER_COUNT, BoardState
from piezo_ilc.service.api.models import AxisState, JogParams, MoveParams, SetParams
from piezo_ilc.service.axis.positioning import (
    DEMO_TARGETS_M,
    operating_phase,
    outcome_lines,
    run_moves,
)
from piezo_ilc.service.errors import CommandRejected
from piezo_ilc.service.ledger import Ledger, WindowKind
from piezo_ilc.sim_bus.board import SimulatedBoard
from piezo_ilc.sim_bus.plant import StepperPlant, load_actuator
from tests.daemon.operation_rig import (
    BoardRecords,
    JammablePlant,
    check_switches_while_walking,
    seed_ledger,
)
from tests.rig import actuator, boards, daemon_config, running_daemon, wait_for, wait_state

TWO_PI = 2.0 * math.pi


def _config(tmp_path: Path, channel: str, **operation: object):
    return daemon_config(tmp_path, [actuator("x", channel, operation={
        "min_position_m": -60e-6, "max_position_m": 60e-6, **operation})],
        learning_worker="thread")


async def _standing_still(board: SimulatedBoard, timeout_s: float = 5.0) -> None:
    """Until the board's f_α is 0 and its encoder has not changed for 50 ms."""
    loop = asyncio.get_running_loop()
    deadline = loop.time() + timeout_s
    last = None
    while loop.time() < deadline:
        counts = board.position_counts
        if board.step_frequency_hz == 0.0 and counts == last:
            return
        last = counts
        await asyncio.sleep(0.05)
    raise AssertionError("the board did not come to a stand")


@pytest.mark.timeout(120)
async def test_moves_land_on_target_and_hold(tmp_path: Path) -> None:
    seed_ledger(tmp_path / "ledger.sqlite3")
    with boards(1) as (channel, _):
        async with running_daemon(_config(tmp_path, channel, learning=False)) as (daemon, rec):
            axis = daemon.axes["x"]
            outcomes = await run_moves(axis, [30e-6, -25e-6, -24.5e-6])
            status = axis.status()
    for outcome in outcomes:
        assert outcome.in_position
        assert outcome.final_rms_m <= 5e-9, outcome
        assert outcome.settle_s <= 0.3, outcome
        assert outcome.overshoot_m <= 20e-9, outcome
    assert status.state is AxisState.HOLDING and status.in_position
    assert status.target_position_m == pytest.approx(-24.5e-6)
    assert status.position_m == pytest.approx(-24.5e-6, abs=10e-9)
    seen = {s.state for s in rec.statuses}
    assert {AxisState.MOVING, AxisState.HOLDING} <= seen


async def test_soft_limits_and_bounds_refuse_with_the_reason(tmp_path: Path) -> None:
    with boards(1) as (channel, _):
        async with running_daemon(_config(tmp_path, channel)) as (daemon, _):
            axis = daemon.axes["x"]
            with pytest.raises(CommandRejected, match="beyond the soft limit max_position_m"):
                await axis.move(MoveParams(position_m=61e-6))
            with pytest.raises(CommandRejected, match="min_position_m"):
                await axis.move(MoveParams(position_m=-1e-3))
            with pytest.raises(CommandRejected, match="above the configured bound"):
                await axis.move(MoveParams(position_m=1e-6, max_step_frequency_hz=50.0))
            with pytest.raises(CommandRejected, match="max_step_frequency_hz"):
                await axis.jog(JogParams(velocity_m_per_s=1e-3))
            assert axis.state is AxisState.IDLE and not axis.task_running


async def test_a_campaign_and_operation_exclude_each_other(tmp_path: Path) -> None:
    with boards(1) as (channel, _):
        async with running_daemon(_config(tmp_path, channel)) as (daemon, _):
            axis = daemon.axes["x"]
            await axis.start()
            with pytest.raises(CommandRejected, match="not during a campaign"):
                await axis.move(MoveParams(position_m=1e-6))
            await axis.stop()
            await axis.hold()
            await wait_state(axis, AxisState.HOLDING)
            with pytest.raises(CommandRejected, match="operating"):
                await axis.start()
            await axis.stop()
            assert axis.state is AxisState.STOPPED


@pytest.mark.timeout(120)
async def test_jog_hold_stop_and_zero(tmp_path: Path) -> None:
    with boards(1) as (channel, (board,)):
        async with running_daemon(_config(tmp_path, channel, learning=False)) as (daemon, _):
            axis = daemon.axes["x"]
            await axis.jog(JogParams(velocity_m_per_s=-20e-6))
            await wait_state(axis, AxisState.JOGGING)
            await wait_for(lambda: axis.live.position_m < -5e-6, "jogging backwards", 10.0)
            # the α -> y map follows the measured step, which the simulator's rate effects
            # (and walking back on forward-learned tables) move by several % of κ
            assert board.step_frequency_hz == pytest.approx(-20e-6 / (TWO_PI * 3e-7), rel=0.1)
            await axis.hold()
            await wait_for(lambda: axis.state is AxisState.HOLDING and axis.live.in_position,
                           "held", 10.0)
            held = axis.live.position_m
            assert held < -5e-6
            await axis.stop()
            assert axis.state is AxisState.STOPPED
            # STOP is the board's controlled ramp to 0: on a loaded machine the axis may
            # say STOPPED before the last of it has run (seen: 212 nm on CI)
            await _standing_still(board)
            machine_before = board.position_counts * METRES_PER_COUNT
            await axis.zero()
            # a user zero: the board's counts (the machine frame) do not move
            # (within the creep of a mover that was just stopped)
            assert axis.status().position_m == pytest.approx(0.0, abs=50e-9)
            assert board.position_counts * METRES_PER_COUNT == pytest.approx(machine_before,
                                                                             abs=50e-9)
            machine_before = axis.frame.offset_m
            outcome, = await run_moves(axis, [2e-6])
            assert outcome.final_rms_m < 5e-9
            # the new zero: 2 µm from where the mover was held, in the user frame
            assert board.position_counts * METRES_PER_COUNT - machine_before == pytest.approx(
                2e-6, abs=10e-9)  # the zero's own machine position + 2 µm
            assert axis.status().machine_position_m == pytest.approx(machine_before + 2e-6,
                                                                      abs=10e-9)


@pytest.mark.timeout(120)
async def test_a_following_error_halts_the_board_within_100_ms(tmp_path: Path) -> None:
    plants: list[JammablePlant] = []

    def factory(seed: int) -> JammablePlant:
        plants.append(JammablePlant(StepperPlant(load_actuator("default"), seed)))
        return plants[-1]

    with boards(1, plant=factory, keep_truth=True) as (channel, (board,)):
        config = _config(tmp_path, channel, learning=False, following_error_limit_m=0.5e-6)
        async with running_daemon(config) as (daemon, _):
            axis = daemon.axes["x"]
            await axis.move(MoveParams(position_m=50e-6))
            await wait_for(lambda: axis.live.position_m > 10e-6, "under way", 10.0)
            plants[-1].jam()
            await wait_state(axis, AxisState.FAULT, timeout_s=10.0)
            reason = axis.reason or ""
            await asyncio.sleep(0.2)
            assert board.state is not BoardState.WALKING
    assert "following error" in reason and "following_error_limit_m" in reason
    seq, alpha_raw, _ = board.truth_arrays()
    time_s = seq / 1e4
    # the board's own record: the last sample at which α still advanced
    moving = np.flatnonzero(np.diff(alpha_raw) != 0)
    halted_at = float(time_s[moving[-1] + 1])
    fault_at = axis.operation.last_fault_time_s  # first sample beyond the limit
    assert fault_at is not None
    print(f"\nfollowing error beyond the limit at board time {fault_at:.4f} s, board halted "
          f"(alpha constant) from {halted_at:.4f} s: {1e3 * (halted_at - fault_at):.1f} ms")
    assert 0.0 <= halted_at - fault_at <= 0.1


@pytest.mark.timeout(120)
async def test_estop_during_a_move_stops_it(tmp_path: Path) -> None:
    with boards(1) as (channel, (board,)):
        async with running_daemon(_config(tmp_path, channel, learning=False)) as (daemon, _):
            axis = daemon.axes["x"]
            await axis.move(MoveParams(position_m=50e-6))
            await wait_for(lambda: board.step_frequency_hz > 10.0, "walking fast", 10.0)
            await axis.estop()
            assert axis.state is AxisState.FAULT and not axis.task_running
            await wait_for(lambda: board.state is BoardState.FAULT, "board e-stopped", 2.0)
            alpha = board.alpha_rad
            await asyncio.sleep(0.1)
            assert board.alpha_rad == alpha and board.step_frequency_hz == 0.0
            with pytest.raises(CommandRejected, match="e-stop"):
                await axis.move(MoveParams(position_m=0.0))


@pytest.mark.timeout(120)
async def test_learning_while_walking_switches_tables_without_stopping(tmp_path: Path) -> None:
    with boards(1, keep_truth=True) as (channel, (board,)):
        async with running_daemon(_config(tmp_path, channel)) as (daemon, rec):
            axis = daemon.axes["x"]
            await run_moves(axis, [-40e-6, 40e-6, -40e-6, 40e-6])
            updates = axis.operation.updates_applied
            switches = list(axis.operation.switches)
            client = axis.board.session.client  # type: ignore[union-attr]
            lost = client.stats.samples_lost
            await axis.set_params(SetParams(operation_learning=False))
            before = len(rec.trials)
            await run_moves(axis, [-40e-6, 40e-6])
            after_off = rec.trials[before:]
    assert updates >= 2 and lost == 0
    check_switches_while_walking(switches, BoardRecords.of(board))
    ledger = Ledger(tmp_path / "ledger.sqlite3", read_only=True)
    try:
        rows = ledger.trial_rows("x", kind=WindowKind.OPERATION)
    finally:
        ledger.close()
    assert rows and all(r.campaign_id is None and r.kind is WindowKind.OPERATION for r in rows)
    assert sum(r.update_applied for r in rows) >= updates
    assert after_off and all("switched off" in (t.reason or "") for t in after_off)
    assert all(t.kind == "operation" and t.campaign_id is None for t in after_off)


@pytest.mark.timeout(120)
async def test_the_demos_operating_phase_after_a_campaign(tmp_path: Path) -> None:
    with boards(1) as (channel, _):
        config = daemon_config(tmp_path, [actuator("x", channel, campaign={
            "trials": 4, "step_frequencies_hz": [10.0, 21.0], "settle_s": 0.0})])
        async with running_daemon(config) as (daemon, _):
            axis = daemon.axes["x"]
            await axis.start()
            await wait_for(lambda: axis.state is AxisState.IDLE and not axis.task_running,
                           "campaign finished", 60.0)
            outcomes = await operating_phase(axis)
            lines = outcome_lines(outcomes)
    print("\n" + "\n".join(lines))
    assert [o.target_m for o in outcomes] == list(DEMO_TARGETS_M)
    assert all(o.in_position and o.final_rms_m < 5e-9 for o in outcomes)
    assert len(lines) == len(outcomes) + 2 and lines[-1].startswith("worst: final RMS")


@pytest.mark.timeout(120)
async def test_a_board_lost_mid_move_faults_and_the_next_move_reconnects(tmp_path: Path) -> None:
    with boards(1) as (channel, (board,)):
        async with running_daemon(_config(tmp_path, channel, learning=False)) as (daemon, _):
            axis = daemon.axes["x"]
            await axis.move(MoveParams(position_m=40e-6))
            await wait_for(lambda: axis.live.position_m > 5e-6, "under way", 10.0)
            board.silent = True  # no telemetry, no heartbeat; it hears nothing either
            await wait_state(axis, AxisState.FAULT, timeout_s=10.0)
            assert "board fault" in (axis.reason or "")
            assert board.watchdog_trips >= 1  # the board halted itself
            board.silent = False
            outcome, = await run_moves(axis, [10e-6])
    assert outcome.in_position and outcome.final_rms_m < 5e-9
