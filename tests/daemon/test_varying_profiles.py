"""f_alpha varying inside a trial (segments, ramps) runs on the board and is learned from."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from piezo_ilc.service.api.models import AxisState
from piezo_ilc.service.axis.window import TWO_PI
from tests.rig import actuator, boards, daemon_config, running_daemon, wait_state


@pytest.mark.timeout(120)
@pytest.mark.parametrize("profile", ["segments", "ramps"])
async def test_varying_profile_trials(tmp_path: Path, profile: str) -> None:
    with boards(1) as (channel, (board,)):
        config = daemon_config(tmp_path, [actuator("x", channel, autostart=True, campaign={
            "trials": 3, "profile": profile, "step_frequencies_hz": [4.0, 16.0],
            "cycles_per_trial": None, "min_duration_s": 1.0})])
        async with running_daemon(config) as (daemon, recorder):
            axis = daemon.axes["x"]
            await wait_state(axis, AxisState.IDLE, AxisState.FAULT, AxisState.PAUSED)
            assert axis.state is AxisState.IDLE, axis.reason
            rows = daemon.ledger.trial_rows("x")
            raws = [daemon.ledger.raw_samples(r.id) for r in rows]
            # A loaded machine may starve the set-point stream (board and daemon share this
            # process): the board's watchdog then holds alpha for a tick. Reported, and
            # harmless to the fit, which needs neither equidistant nor moving samples.
            print(f"board fault flags {board.fault_flags!r}, overruns {board.overruns}")
    assert all(t.update_applied for t in recorder.trials), [t.reason for t in recorder.trials]
    rms = [t.metrics.rms_trend_deviation_m for t in recorder.trials if t.metrics is not None]
    assert rms[-1] < rms[0]
    for row, raw in zip(rows, raws, strict=True):
        assert raw is not None
        # the board really ran a varying f_alpha: compare the first and last 0.15 s
        rate = 10_000.0
        window = int(0.15 * rate)
        f_start = (raw.alpha[window] - raw.alpha[0]) / TWO_PI / (window / rate)
        f_end = (raw.alpha[-1] - raw.alpha[-1 - window]) / TWO_PI / (window / rate)
        assert max(f_start, f_end) / min(f_start, f_end) > 1.8, (row.profile, f_start, f_end)
        # and the trial is a whole number of cycles from a cycle boundary
        cycles = (raw.alpha[-1] - raw.alpha[0]) / TWO_PI
        assert abs(cycles - round(cycles)) < 0.01
        stalls = int(np.sum(np.diff(raw.alpha) <= 0))
        assert np.all(np.diff(raw.alpha) >= 0), stalls
        print(row.profile, f"{f_start=:.2f} {f_end=:.2f} stalled samples {stalls}")
