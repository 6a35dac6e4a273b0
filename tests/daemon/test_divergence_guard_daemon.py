"""The divergence guard in the daemon: gamma*c beyond 2 (c_hat wrong) is caught and reverted."""

from __future__ import annotations

import dataclasses
from pathlib import Path

import pytest

from piezo_ilc.service.api.models import AxisState
from piezo_ilc.service.learning import RateAwareState
from piezo_ilc.service.ledger import StateSource, TrialVerdict
from piezo_ilc.sim_bus.plant import load_actuator
from tests.rig import actuator, boards, daemon_config, running_daemon, wait_state


@pytest.mark.timeout(120)
async def test_diverging_learning_is_reverted_and_paused(tmp_path: Path) -> None:
    default = load_actuator("default")
    # The true shear gain is twice the designer's c_hat: gamma*c_hat = 1.5 passes the
    # configured bound, but the true gamma*c = 3 makes every update overshoot (factor -2).
    plant = dataclasses.replace(
        default,
        shear_gain_group1_m_per_v=2 * default.shear_gain_group1_m_per_v,
        shear_gain_group2_m_per_v=2 * default.shear_gain_group2_m_per_v,
    )
    with boards(1, plant=plant) as (channel, _):
        config = daemon_config(tmp_path, [actuator(
            "x", channel, autostart=True, learning={"gain_ratio": 1.5},
            campaign={"trials": 12, "step_frequencies_hz": [10.0], "cycles_per_trial": 3})])
        async with running_daemon(config) as (daemon, recorder):
            axis = daemon.axes["x"]
            await wait_state(axis, AxisState.PAUSED, AxisState.IDLE, AxisState.FAULT)
            assert axis.state is AxisState.PAUSED, axis.reason
            assert axis.reason is not None and axis.reason.startswith("divergence guard")
            paused_reason = axis.reason
            stored = daemon.ledger.latest_state("x")
            rows = daemon.ledger.trial_rows("x")
    trials = recorder.trials
    assert len(trials) < 12
    tripped = trials[-1]
    assert not tripped.update_applied and tripped.reason == paused_reason
    rms = [t.metrics.rms_trend_deviation_m for t in trials if t.metrics is not None]
    best = min(range(len(rms)), key=rms.__getitem__)
    print("\nRMS(e_td) per trial [nm]:", [round(r * 1e9, 2) for r in rms],
          f"-> reverted to iteration {trials[best].iteration}")
    assert rms[-1] > 1.5 * rms[best]
    assert stored is not None and stored.source is StateSource.REVERT
    assert stored.iteration == trials[best].iteration
    assert RateAwareState.from_json(stored.state_json).iteration == stored.iteration
    assert rows[-1].verdict is TrialVerdict.REVERTED
    assert rows[-1].reason is not None and rows[-1].reason.startswith("divergence guard")
    assert rows[-1].new_state_id == stored.id  # revert committed with the trial
