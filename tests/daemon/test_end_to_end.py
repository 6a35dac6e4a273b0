"""Acceptance: the default campaign on the simulated board, learning down to the noise floor."""

from __future__ import annotations

from collections.abc import Callable
from pathlib import Path

import pytest

from piezo_ilc.service.api.models import AxisState
from piezo_ilc.service.experiments.analysis import noise_floor
from piezo_ilc.sim_bus.plant import load_actuator
from tests.rig import boards, daemon_config, running_daemon, wait_state

FLOOR_FACTOR = 1.5


@pytest.mark.slow  # > 20 s: CI runs it in the slow step (pytest -m slow)
@pytest.mark.timeout(400)
async def test_default_campaign_converges_to_noise_floor(
    tmp_path: Path, record_property: Callable[[str, object], None]
) -> None:
    with boards(1, seed=3) as (channel, _):
        config = daemon_config(tmp_path, [{
            "name": "x", "node_id": 1, "fd": True, "autostart": True,
            "bus": {"interface": "virtual", "channel": channel, "fd": True},
        }])  # default campaign: 20 trials cycling 1, 10, 21, 17 Hz
        async with running_daemon(config) as (daemon, recorder):
            axis = daemon.axes["x"]
            await wait_state(axis, AxisState.IDLE, AxisState.FAULT, AxisState.PAUSED,
                             timeout_s=300.0)
            assert axis.state is AxisState.IDLE, axis.reason
            assert axis.reason == "campaign finished"
            history = axis.history(100)

    trials = recorder.trials_of("x")
    assert [t.trial_index for t in trials] == list(range(20))
    assert all(t.update_applied for t in trials), [t.reason for t in trials]
    assert [t.mean_step_frequency_hz for t in trials[:4]] == pytest.approx([1, 10, 21, 17])
    rms_td = [t.metrics.rms_trend_deviation_m for t in trials if t.metrics is not None]
    rms = [t.metrics.rms_error_m for t in trials if t.metrics is not None]
    params = load_actuator("default")
    last = trials[-1]
    duration_s = last.samples_received / 10_000
    floor = noise_floor(params, last.mean_step_frequency_hz, duration_s, seed=11)
    ratio = rms_td[-1] / floor

    lines = ["trial  f[Hz]  RMS(e) [nm]  RMS(e_td) [nm]  lost"]
    for t in trials:
        assert t.metrics is not None
        lines.append(f"{t.trial_index:5d}  {t.mean_step_frequency_hz:5.1f}  "
                     f"{t.metrics.rms_error_m * 1e9:11.3f}  "
                     f"{t.metrics.rms_trend_deviation_m * 1e9:14.4f}  {t.samples_lost:4d}")
    lines.append(f"noise floor at {last.mean_step_frequency_hz:g} Hz, {duration_s:.2f} s: "
                 f"{floor * 1e9:.4f} nm; final RMS(e_td) / floor = {ratio:.3f}")
    print("\n" + "\n".join(lines))
    record_property("rms_trend_deviation_nm", [round(v * 1e9, 4) for v in rms_td])
    record_property("rms_error_nm", [round(v * 1e9, 3) for v in rms])
    record_property("noise_floor_nm", round(floor * 1e9, 4))
    record_property("final_over_floor", round(ratio, 3))

    assert rms_td[-1] < rms_td[0] / 5.0
    # falls over the campaign: each frequency's last visit beats its first
    for k in range(4):
        assert rms_td[16 + k] < rms_td[k]
    assert ratio < FLOOR_FACTOR, "\n".join(lines)
    assert [h.trial_index for h in history] == list(range(20))
    assert history[-1].metrics is not None
    assert history[-1].metrics.rms_trend_deviation_m == pytest.approx(rms_td[-1], rel=1e-12)
