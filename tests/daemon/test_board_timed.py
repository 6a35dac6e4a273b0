"""Board-timed motion through the daemon: host stalls longer than the lead end in the
board's own controlled stop, named in the status; windows walked across one are refused."""

from __future__ import annotations

import math
import time
from pathlib import Path

import numpy as np
import pytest

from piezo_ilc.drivers.protocol.constants import ALPHA_SCALE_RAD, SAMPLE_RATE_HZ, FaultFlag
from piezo_ilc.service.api.models import AxisState, JogParams
from piezo_ilc.service.axis.positioning import run_moves
from piezo_ilc.service.ledger import Ledger, TrialVerdict, WindowKind
from tests.daemon.operation_rig import seed_ledger
from tests.rig import actuator, boards, daemon_config, running_daemon, wait_for, wait_state

DECELERATION_HZ_PER_S = 200.0  # [actuators.motion] default


def _block_the_loop(seconds: float) -> None:
    """The host stall under test: the daemon's event loop does nothing for a while."""
    time.sleep(seconds)


@pytest.mark.timeout(120)
async def test_a_stall_longer_than_the_lead_mid_jog_is_a_controlled_stop(tmp_path: Path) -> None:
    with boards(1, keep_truth=True) as (channel, (board,)):
        seed_ledger(tmp_path / "ledger.sqlite3")
        config = daemon_config(tmp_path, [actuator("x", channel, operation={
            "min_position_m": -200e-6, "max_position_m": 200e-6, "learning": False})])
        async with running_daemon(config) as (daemon, _):
            axis = daemon.axes["x"]
            await axis.jog(JogParams(velocity_m_per_s=20e-6))
            await wait_for(lambda: board.step_frequency_hz > 5.0, "jogging", 10.0)
            _block_the_loop(1.0)  # four times the 0.25 s lead
            await wait_for(lambda: axis.operation.motion_note is not None, "stop noted", 10.0)
            status = axis.status()
            assert axis.state is not AxisState.FAULT, axis.reason
            assert status.reason is not None and "underrun" in status.reason
            assert "board: UNDERRUN" in status.faults
            (tick, cause), = board.controlled_stops
            assert cause == "underrun" and board.watchdog_trips == 0
            # the stop is the board's ramp at the configured deceleration: no jump in alpha
            seq, alpha_raw, _ = board.truth_arrays()
            alpha = alpha_raw * ALPHA_SCALE_RAD
            f = np.diff(alpha) / (2 * math.pi) * SAMPLE_RATE_HZ
            k = int(np.searchsorted(seq, tick))
            assert np.max(np.abs(np.diff(f[k - 100:k + 1500]))) < 1.0  # Hz per sample
            ramp = f[k:k + 1500]
            moving = ramp[np.abs(ramp) > 0.5]
            assert moving.size > 10
            measured = float(moving[0] - moving[-1]) / (moving.size / SAMPLE_RATE_HZ)
            assert measured == pytest.approx(DECELERATION_HZ_PER_S, rel=0.1)
            # and the daemon goes on: a move after it lands
            outcome, = await run_moves(axis, [0.0])
            assert outcome.in_position and outcome.final_rms_m < 5e-9
            assert axis.state is AxisState.HOLDING


@pytest.mark.timeout(180)
async def test_a_campaign_window_walked_across_a_stall_is_refused(tmp_path: Path) -> None:
    with boards(1) as (channel, (board,)):
        config = daemon_config(tmp_path, [actuator("x", channel, autostart=True, campaign={
            "trials": 4, "step_frequencies_hz": [5.0], "cycles_per_trial": 15})])
        async with running_daemon(config) as (daemon, recorder):
            axis = daemon.axes["x"]
            await wait_for(lambda: len(recorder.trials_of("x")) >= 1, "a first trial", 60.0)
            await wait_for(lambda: axis.live.trial_progress > 0.2, "the second under way", 30.0)
            _block_the_loop(1.0)
            await wait_state(axis, AxisState.IDLE, AxisState.PAUSED, AxisState.FAULT,
                             timeout_s=120.0)
            assert axis.state is AxisState.IDLE, axis.reason
            refused = axis.operation._books.interrupted_windows
        assert board.underruns >= 1 and FaultFlag.UNDERRUN in board.fault_flags
    trials = recorder.trials_of("x")
    stopped = [t for t in trials if t.reason and "stopped on its own" in t.reason]
    assert len(stopped) == refused >= 1, [t.reason for t in trials]
    assert all(not t.update_applied for t in stopped)
    # none learned across the board's stop: every learned window's span is clear of it
    stops = [tick / SAMPLE_RATE_HZ for tick, _ in board.controlled_stops]
    ledger = Ledger(tmp_path / "ledger.sqlite3", read_only=True)
    try:
        for row in ledger.trial_rows("x", 100, WindowKind.CAMPAIGN):
            raw = ledger.raw_samples(row.id)
            if raw is None or row.verdict is not TrialVerdict.LEARNED:
                continue
            assert not any(raw.time_s[0] <= t <= raw.time_s[-1] for t in stops)
    finally:
        ledger.close()
