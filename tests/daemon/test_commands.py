"""Operator commands: each allowed only in its states, each with a reason when refused."""

from __future__ import annotations

import sqlite3
from pathlib import Path

import pytest

from piezo_ilc.drivers.protocol.constants import BoardState
from piezo_ilc.service.api.models import AxisState, SetParams
from piezo_ilc.service.daemon import Daemon
from piezo_ilc.service.errors import CommandRejected, DaemonError
from tests.rig import (
    Recorder,
    actuator,
    boards,
    daemon_config,
    running_daemon,
    wait_for,
    wait_state,
)


def _campaigns(path: Path) -> list[tuple[int, str, str | None]]:
    with sqlite3.connect(path) as conn:
        return [(int(a), b, c) for a, b, c in
                conn.execute("SELECT id, status, reason FROM campaigns ORDER BY id")]


@pytest.mark.timeout(180)
async def test_command_state_machine(tmp_path: Path) -> None:
    with boards(1) as (channel, (board,)):
        config = daemon_config(tmp_path, [actuator(
            "x", channel, campaign={"trials": 30, "cycles_per_trial": 4})])
        recorder = Recorder()
        daemon = Daemon(config)
        daemon.add_observer(recorder)
        with pytest.raises(DaemonError):
            daemon.ledger  # noqa: B018 - not started yet
        await daemon.start()
        try:
            axis = daemon.axes["x"]
            assert axis.state is AxisState.IDLE  # autostart is off
            for command in (axis.pause, axis.resume, axis.stop, axis.abort):
                with pytest.raises(CommandRejected) as refused:
                    await command()
                assert "idle" in refused.value.reason
            assert isinstance(refused.value, ValueError)

            await axis.start()
            with pytest.raises(CommandRejected, match="already running"):
                await axis.start()
            await wait_for(lambda: axis.state is AxisState.RUNNING, "running")
            await axis.pause()
            await wait_state(axis, AxisState.PAUSED)
            assert axis.reason == "paused by operator"
            trials_when_paused = len(recorder.trials)
            assert trials_when_paused >= 1  # the running trial was finished and learned
            with pytest.raises(CommandRejected, match="not allowed while x is paused"):
                await axis.pause()
            await axis.resume()
            await wait_for(lambda: len(recorder.trials) > trials_when_paused, "next trial")

            await axis.stop()
            assert axis.state is AxisState.STOPPED and axis.reason == "stopped by operator"
            await wait_for(lambda: board.step_frequency_hz == 0.0, "board stopped")
            campaign_id = axis.status().campaign_id
            assert _campaigns(config.ledger.path)[-1] == (campaign_id, "paused",
                                                           "stopped by operator")
            done = len(recorder.trials)
            await axis.start()  # continues the unfinished campaign
            await wait_for(lambda: len(recorder.trials) > done, "trial after restart")
            assert recorder.trials[-1].campaign_id == campaign_id
            assert recorder.trials[-1].trial_index == done

            await axis.estop()
            assert axis.state is AxisState.FAULT
            assert axis.reason == "emergency stop by operator"
            await wait_for(lambda: board.state is BoardState.FAULT, "board in FAULT")
            # the board's latched bits reach the status payload (POWER_ON is not a fault)
            await wait_for(lambda: "board: ESTOP" in axis.status().faults, "board e-stop bit")
            assert "board: POWER_ON" not in axis.status().faults
            # the daemon never clears an e-stop on its own: start is refused until the
            # operator's clear_fault
            with pytest.raises(CommandRejected, match=r"e-stop .* is latched; clear_fault first"):
                await axis.start()
            assert board.state is BoardState.FAULT
            await axis.clear_fault()
            assert axis.state is AxisState.STOPPED  # the campaign can continue
            await axis.start()
            await wait_for(lambda: axis.state is AxisState.RUNNING, "running after e-stop")
            assert board.state is not BoardState.FAULT
            await wait_for(lambda: not any(f.startswith("board:") for f in axis.status().faults),
                           "board faults cleared")

            await axis.abort()
            assert axis.state is AxisState.IDLE
            assert _campaigns(config.ledger.path)[-1][1:] == ("aborted", "aborted by operator")
            await axis.start()
            await wait_for(lambda: axis.status().campaign_id not in (None, campaign_id),
                           "a new campaign")
            history = axis.history(5)
            assert 1 <= len(history) <= 5
            with pytest.raises(CommandRejected):
                axis.history(0)
        finally:
            await daemon.stop()
            await daemon.stop()  # idempotent
    states = {s.state for s in recorder.statuses}
    assert {AxisState.IDLE, AxisState.RUNNING, AxisState.LEARNING, AxisState.PAUSED,
            AxisState.STOPPED, AxisState.FAULT, AxisState.UPLOADING} <= states


@pytest.mark.timeout(120)
async def test_set_params_validates_then_applies(tmp_path: Path) -> None:
    with boards(1) as (channel, _):
        config = daemon_config(tmp_path, [actuator("x", channel)])
        async with running_daemon(config) as (daemon, recorder):
            axis = daemon.axes["x"]
            with pytest.raises(CommandRejected, match="set refused"):
                await axis.set_params(SetParams(learning_gain=1e12))  # gamma*c_hat > 2
            with pytest.raises(CommandRejected, match="set refused"):
                # frequencies valid, gain not: nothing may change
                await axis.set_params(SetParams(
                    learning_gain=1e12, cycles_per_trial=7, step_frequencies_hz=[30.0]))
            await axis.set_params(SetParams(cycles_per_trial=2, step_frequencies_hz=[20.0]))
            await axis.set_params(SetParams(learning_gain=2e8))  # gamma*c_hat = 0.6
            assert axis.status().iteration == 0
            await axis.start()
            await wait_state(axis, AxisState.IDLE, AxisState.FAULT, AxisState.PAUSED)
            assert axis.state is AxisState.IDLE, axis.reason
    assert len(recorder.trials) == 4
    assert all(t.mean_step_frequency_hz == pytest.approx(20.0) for t in recorder.trials)
    assert all("2 cycles" in t.profile for t in recorder.trials)


async def test_unreachable_bus_fails_start(tmp_path: Path) -> None:
    config = daemon_config(tmp_path, [{
        "name": "x", "bus": {"interface": "socketcan", "channel": "nonexistent-can9"}}])
    daemon = Daemon(config)
    with pytest.raises(OSError, match="nonexistent-can9"):
        await daemon.start()
    await daemon.stop()


async def test_absent_board_faults_and_retries(tmp_path: Path) -> None:
    with boards() as (channel, _):  # a bus without any board
        config = daemon_config(tmp_path, [actuator("x", channel, autostart=True)])
        daemon = Daemon(config)
        await daemon.start()
        try:
            axis = daemon.axes["x"]
            await wait_state(axis, AxisState.FAULT, timeout_s=30.0)
            assert axis.reason is not None and "BoardTimeout" in axis.reason
            await axis.stop()
            assert axis.state is AxisState.STOPPED
        finally:
            await daemon.stop()


@pytest.mark.timeout(120)
async def test_stop_while_learning_then_start_repeats_nothing(tmp_path: Path) -> None:
    with boards(1) as (channel, _):
        config = daemon_config(tmp_path, [actuator("x", channel, campaign={"trials": 3})])
        async with running_daemon(config) as (daemon, _):
            axis = daemon.axes["x"]
            await axis.start()
            await wait_state(axis, AxisState.LEARNING)
            await axis.stop()  # the worker thread may still commit the trial
            await axis.start()
            await wait_state(axis, AxisState.IDLE, AxisState.FAULT, AxisState.PAUSED)
            assert axis.state is AxisState.IDLE, axis.reason
            rows = daemon.ledger.trial_rows("x")
    assert [r.trial_index for r in rows] == [0, 1, 2]
    assert [r.iteration for r in rows] == [0, 1, 2]


@pytest.mark.timeout(60)
async def test_set_refuses_trials_too_short_to_learn_from(tmp_path: Path) -> None:
    # The case: a 21 Hz trial of 5 cycles at classic CAN's 1 kHz telemetry is 238
    # samples for 201 parameters per knot; such an update was applied once and the next
    # RMS(e_td) went 1.26 -> 11.84 nm. Refused up front now, with the minimum named.
    with boards(1, fd=False) as (channel, _):
        config = daemon_config(tmp_path, [actuator(
            "x", channel, fd=False, bus={"fd": False},
            campaign={"step_frequencies_hz": [21.0], "cycles_per_trial": 20})])
        async with running_daemon(config) as (daemon, _):
            axis = daemon.axes["x"]
            with pytest.raises(CommandRejected, match=r"5 cycles at 21 Hz.*at least 17 whole"):
                await axis.set_params(SetParams(cycles_per_trial=5))
            await axis.set_params(SetParams(cycles_per_trial=17))  # the minimum is enough
