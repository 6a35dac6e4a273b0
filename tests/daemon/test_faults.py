"""Faults during a campaign: board lost, upload rejected, telemetry loss."""

from __future__ import annotations

import asyncio
import sqlite3
import time
from pathlib import Path

import can
import pytest

from piezo_ilc.drivers.protocol import codec
from piezo_ilc.drivers.protocol.constants import (
    COMMAND_ID,
    BoardState,
    Command,
    FaultFlag,
    UploadStatus,
    frame_id,
)
from piezo_ilc.service.api.models import AxisState
from piezo_ilc.service.axis.runner import ESTOP_LATCHED
from piezo_ilc.service.errors import CommandRejected
from tests.rig import (
    actuator,
    boards,
    daemon_config,
    running_daemon,
    wait_for,
    wait_state,
)


def _ledger_trials(path: Path, name: str) -> list[tuple[int, int, int]]:
    with sqlite3.connect(path) as conn:
        rows = conn.execute(
            "SELECT trial_index, iteration, verdict = 'learned' FROM trials WHERE actuator=? "
            "ORDER BY id", (name,)).fetchall()
    return [(int(a), int(b), int(c)) for a, b, c in rows]


@pytest.mark.timeout(180)
async def test_board_lost_mid_trial_faults_keeps_state_and_recovers(tmp_path: Path) -> None:
    with boards(1) as (channel, (board,)):
        config = daemon_config(tmp_path, [actuator(
            "x", channel, autostart=True,
            campaign={"trials": 4, "cycles_per_trial": 10})])  # 1 s trials at 10 Hz
        async with running_daemon(config) as (daemon, recorder):
            axis = daemon.axes["x"]
            await wait_for(lambda: len(recorder.trials) >= 1 and axis.state is AxisState.RUNNING
                           and axis.live.trial_progress > 0.2, "second trial under way")
            committed = axis.status().iteration
            board.silent = True  # the board vanishes mid-trial
            await wait_state(axis, AxisState.FAULT)
            assert axis.reason is not None and "Board" in axis.reason
            assert axis.status().faults == [axis.reason]
            await wait_for(lambda: board.step_frequency_hz == 0.0, "board halted by watchdog")
            assert axis.status().iteration == committed  # learned state kept
            stored = daemon.ledger.latest_state("x")
            assert stored is not None and stored.iteration == committed
            with pytest.raises(ValueError, match="not allowed"):
                await axis.resume()

            board.silent = False  # the board returns
            await wait_state(axis, AxisState.PAUSED)
            assert axis.reason is not None and axis.reason.startswith("board back")
            await axis.resume()
            await wait_state(axis, AxisState.IDLE, AxisState.FAULT, AxisState.PAUSED)
            assert axis.state is AxisState.IDLE, axis.reason
    rows = _ledger_trials(config.ledger.path, "x")
    assert [r[0] for r in rows] == [0, 1, 2, 3]  # the interrupted trial was re-run, once
    assert [r[1] for r in rows] == [0, 1, 2, 3]
    assert all(r[2] for r in rows)


@pytest.mark.timeout(120)
async def test_rejected_upload_keeps_old_tables_and_pauses(tmp_path: Path) -> None:
    with boards(1) as (channel, (board,)):
        config = daemon_config(tmp_path, [actuator("x", channel, autostart=True)])
        async with running_daemon(config) as (daemon, recorder):
            axis = daemon.axes["x"]
            await wait_for(lambda: axis.state is AxisState.RUNNING, "first trial running")
            first_crc = recorder.waveforms[0].table_crc32
            board.reject_uploads = UploadStatus.CRC_MISMATCH
            await wait_state(axis, AxisState.PAUSED, AxisState.FAULT)
            assert axis.state is AxisState.PAUSED
            assert axis.reason is not None and "upload rejected" in axis.reason
            assert "CRC_MISMATCH" in axis.reason
            assert board.table_crcs[board.active_bank] == first_crc  # old tables stay
            assert len(recorder.trials) == 1 and recorder.trials[0].update_applied
            with sqlite3.connect(config.ledger.path) as conn:
                status, reason = conn.execute(
                    "SELECT status, reason FROM campaigns").fetchone()
            assert status == "paused" and "upload rejected" in reason

            board.reject_uploads = None
            await axis.resume()
            await wait_state(axis, AxisState.IDLE, AxisState.FAULT, AxisState.PAUSED)
            assert axis.state is AxisState.IDLE, axis.reason
            assert board.table_crcs[board.active_bank] == recorder.waveforms[-1].table_crc32
            assert len(recorder.waveforms) == 4  # one accepted upload per trial


@pytest.mark.timeout(120)
async def test_ten_percent_telemetry_loss_is_learned_from(tmp_path: Path) -> None:
    with boards(1) as (channel, (board,)):
        board.telemetry_drop_fraction = 0.10
        config = daemon_config(tmp_path, [actuator(
            "x", channel, autostart=True, campaign={"trials": 3, "cycles_per_trial": 5})])
        async with running_daemon(config) as (daemon, recorder):
            await wait_state(daemon.axes["x"], AxisState.IDLE, AxisState.FAULT,
                             AxisState.PAUSED)
    trials = recorder.trials
    assert len(trials) == 3
    for t in trials:
        fraction = t.samples_lost / (t.samples_lost + t.samples_received)
        assert 0.05 < fraction < 0.15, fraction
        assert t.update_applied, t.reason
    rms = [t.metrics.rms_trend_deviation_m for t in trials if t.metrics is not None]
    assert rms[-1] < rms[0]
    rows = _ledger_trials(config.ledger.path, "x")
    assert [r[1] for r in rows] == [0, 1, 2]


@pytest.mark.timeout(120)
async def test_too_much_loss_is_refused_with_reason(tmp_path: Path) -> None:
    with boards(1) as (channel, (board,)):
        board.telemetry_drop_fraction = 0.10
        recording = tmp_path / "traffic.blf"
        config = daemon_config(tmp_path, [actuator(
            "x", channel, autostart=True, max_loss_fraction=0.05,
            bus={"log_path": str(recording)},
            campaign={"trials": 2, "cycles_per_trial": 3})])
        async with running_daemon(config) as (daemon, recorder):
            axis = daemon.axes["x"]
            await wait_state(axis, AxisState.IDLE, AxisState.FAULT, AxisState.PAUSED)
            # every window refused: not a finished campaign (issue 18), a fault with the why
            assert axis.state is AxisState.FAULT
            assert axis.reason is not None and "without a single update" in axis.reason
            assert "samples lost" in axis.reason
    assert len(recorder.trials) == 2
    for t in recorder.trials:
        assert not t.update_applied
        assert t.reason is not None and "samples lost" in t.reason
        assert t.metrics is not None  # still measured, just not learned from
        assert t.iteration == 0
    assert _ledger_trials(config.ledger.path, "x") == [(0, 0, 0), (1, 0, 0)]
    # the bus traffic was recorded (bus.log_path) and reads back with python-can
    frames = list(can.LogReader(str(recording)))
    assert len(frames) > 100


@pytest.mark.timeout(120)
async def test_classic_can_decimated_telemetry_with_loss(tmp_path: Path) -> None:
    # Classic CAN carries one sample per block of ten (1 kHz): loss is counted in blocks.
    # The sample's offset in its block is dithered, so even at exactly 10 Hz, which divides
    # 1 kHz, the angles do not repeat every cycle: both trials are learned from (M = 100).
    with boards(1, fd=False) as (channel, (board,)):
        board.telemetry_drop_fraction = 0.10
        config = daemon_config(tmp_path, [actuator(
            "x", channel, autostart=True, fd=False, bus={"fd": False},
            campaign={"trials": 2, "step_frequencies_hz": [10.0, 9.7],
                      "cycles_per_trial": 10})])
        async with running_daemon(config) as (daemon, recorder):
            await wait_state(daemon.axes["x"], AxisState.IDLE, AxisState.FAULT,
                             AxisState.PAUSED)
    assert len(recorder.trials) == 2
    for t in recorder.trials:
        total = t.samples_received + t.samples_lost
        assert 900 <= total <= 1100  # about 10 cycles at 10 Hz, 1 kHz telemetry
        assert 0.04 < t.samples_lost / total < 0.16
        assert t.update_applied, t.reason


@pytest.mark.timeout(120)
async def test_classic_can_at_10_hz_is_learned_from_with_exact_loss(tmp_path: Path) -> None:
    # Before dithering, a 10 Hz trial on classic CAN saw 100 angles and was refused
    # (TooFewDistinctAngles for the 202 basis functions of the default M = 100).
    with boards(1, fd=False) as (channel, _):
        config = daemon_config(tmp_path, [actuator(
            "x", channel, autostart=True, fd=False, bus={"fd": False},
            campaign={"trials": 1, "step_frequencies_hz": [10.0], "cycles_per_trial": 10})])
        assert config.actuators[0].learning.harmonics == 100
        async with running_daemon(config) as (daemon, recorder):
            await wait_state(daemon.axes["x"], AxisState.IDLE, AxisState.FAULT,
                             AxisState.PAUSED)
    (trial,) = recorder.trials
    assert trial.update_applied, trial.reason
    # nothing is lost on the virtual bus, and the window is counted in blocks: one
    # sample per block of ten board samples, 10 cycles at 10 Hz = 1000 blocks
    assert trial.samples_lost == 0
    assert 990 <= trial.samples_received <= 1010
    assert _ledger_trials(config.ledger.path, "x") == [(0, 0, 1)]


@pytest.mark.timeout(120)
async def test_a_rogue_estop_is_a_latched_fault_the_daemon_never_clears(tmp_path: Path) -> None:
    # Another node e-stops the board mid-trial: the axis must report the latched e-stop
    # and stay in FAULT, and no probe of the daemon's may send CLEAR_FAULT.
    with boards(1) as (channel, (board,)):
        config = daemon_config(tmp_path, [actuator(
            "x", channel, autostart=True,
            campaign={"trials": 3, "step_frequencies_hz": [5.0], "cycles_per_trial": 20})])
        async with running_daemon(config) as (daemon, _):
            axis = daemon.axes["x"]
            await wait_state(axis, AxisState.RUNNING)
            await wait_for(lambda: board.step_frequency_hz > 0.0, "walking")
            rogue = can.Bus(interface="virtual", channel=channel)
            try:
                sent = time.monotonic()
                rogue.send(can.Message(
                    arbitration_id=frame_id(COMMAND_ID, 1), is_extended_id=False,
                    data=codec.encode_command(codec.make_command(Command.ESTOP, 77, 0))))
                await wait_state(axis, AxisState.FAULT, timeout_s=30.0)
                seen_s = time.monotonic() - sent
            finally:
                rogue.shutdown()
            assert axis.reason == ESTOP_LATCHED
            assert "board: ESTOP" in axis.status().faults
            # no recovery loop probing (and clearing) the board: the task ends
            await wait_for(lambda: not axis.task_running, "the campaign task ends")
            await asyncio.sleep(1.0)
            assert board.state is BoardState.FAULT and FaultFlag.ESTOP in board.fault_flags
            with pytest.raises(CommandRejected, match="e-stop"):
                await axis.start()
    print(f"\nrogue e-stop seen by the axis after {seen_s * 1e3:.0f} ms (heartbeat 50 ms)")
    # functional bound, not a benchmark: without the heartbeat check it is the trial's
    # 13 s timeout
    assert seen_s < 3.0
