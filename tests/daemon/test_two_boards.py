"""Two simulated boards on one bus run their campaigns concurrently without interfering."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from piezo_ilc.service.api.models import AxisState
from piezo_ilc.service.learning import RateAwareState
from tests.rig import actuator, boards, daemon_config, running_daemon, wait_state


@pytest.mark.timeout(180)
async def test_two_boards_one_bus(tmp_path: Path) -> None:
    with boards(1, 2, seed=5) as (channel, (board_a, board_b)):
        config = daemon_config(tmp_path, [
            actuator("a", channel, node_id=1, autostart=True,
                     campaign={"trials": 4, "step_frequencies_hz": [10.0, 17.0]}),
            actuator("b", channel, node_id=2, autostart=True,
                     campaign={"trials": 3, "step_frequencies_hz": [21.0],
                               "cycles_per_trial": 6}),
        ])
        async with running_daemon(config) as (daemon, recorder):
            axes = daemon.axes
            assert set(axes) == {"a", "b"}
            for axis in axes.values():
                await wait_state(axis, AxisState.IDLE, AxisState.FAULT, AxisState.PAUSED)
                assert axis.state is AxisState.IDLE, axis.reason
            states = {n: daemon.ledger.latest_state(n) for n in ("a", "b")}
    trials_a, trials_b = recorder.trials_of("a"), recorder.trials_of("b")
    assert [t.trial_index for t in trials_a] == [0, 1, 2, 3]
    assert [t.trial_index for t in trials_b] == [0, 1, 2]
    assert [t.mean_step_frequency_hz for t in trials_a] == pytest.approx([10, 17, 10, 17])
    assert all(t.mean_step_frequency_hz == pytest.approx(21.0) for t in trials_b)
    for t in trials_a + trials_b:
        assert t.update_applied, t.reason
        assert t.samples_lost == 0  # neither board's telemetry was taken for the other's
    # each board runs the selection last published for it (the waveform's CRC is the
    # selection's, as the board reports it in STATUS)
    last_a = [w for w in recorder.waveforms if w.actuator == "a"][-1]
    last_b = [w for w in recorder.waveforms if w.actuator == "b"][-1]
    assert board_a.running_crc() == last_a.table_crc32
    assert board_b.running_crc() == last_b.table_crc32
    assert last_a.table_crc32 != last_b.table_crc32
    # separate learning states, each advanced by its own trials
    stored_a, stored_b = states["a"], states["b"]
    assert stored_a is not None and stored_b is not None
    state_a = RateAwareState.from_json(stored_a.state_json)
    state_b = RateAwareState.from_json(stored_b.state_json)
    assert (state_a.iteration, state_b.iteration) == (4, 3)
    assert not np.allclose(state_a.knots[0].theta_u, state_b.knots[0].theta_u)
    # live telemetry of both axes, error relative to each trial's first sample
    for name in ("a", "b"):
        live = [p for p in recorder.telemetry if p.actuator == name]
        assert live
        errors = [e for p in live for e in p.error_m]
        assert max(abs(e) for e in errors) < 2e-6
    for trials in (trials_a, trials_b):
        rms = [t.metrics.rms_trend_deviation_m for t in trials if t.metrics is not None]
        assert rms[-1] < rms[0]
