"""Acceptance: the default campaign on the simulated board, learning down to the noise floor
at every step frequency (issue 11: the rate-aware model), visited or not."""

from __future__ import annotations

from collections.abc import Callable
from pathlib import Path

import pytest

from piezo_ilc.service.api.models import AxisState, SetParams, TrialPayload
from piezo_ilc.service.experiments.analysis import noise_floor, noise_floors
from piezo_ilc.sim_bus.plant import load_actuator
from tests.rig import boards, daemon_config, running_daemon, wait_for, wait_state

FLOOR_FACTOR = 1.5
# issue 11's limits after the 20-trial campaign, at every learned and unvisited frequency
RMS_ERROR_FACTOR = 3.0
RMS_TREND_FACTOR = 1.2
UNVISITED_HZ = (5.0, 14.0)
TELEMETRY_HZ = 10_000  # CAN FD telemetry: one sample per 0.1 ms


def _over_floor(trial: TrialPayload) -> tuple[float, float]:
    """RMS(e) and RMS(e_td) of a trial over their noise floors (the same trial on the
    actuator with only the measurement left)."""
    assert trial.metrics is not None
    floors = noise_floors(load_actuator("default"), trial.mean_step_frequency_hz,
                          trial.samples_received / TELEMETRY_HZ, seed=11)
    return (trial.metrics.rms_error_m / floors.error,
            trial.metrics.rms_trend_deviation_m / floors.trend_deviation)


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
            # then trials at frequencies never visited: each runs the tables the model
            # interpolates there (a dwell at 5 Hz makes its own knot; 14 Hz still runs
            # the 10/17 Hz blend)
            await axis.set_params(SetParams(step_frequencies_hz=list(UNVISITED_HZ)))
            await axis.start()
            await wait_for(lambda: len(recorder.trials_of("x")) >= 22, "two more trials",
                           timeout_s=120.0)
            await axis.stop()

    unvisited = recorder.trials_of("x")[20:22]
    trials = recorder.trials_of("x")[:20]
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
    lines.append("after the campaign (floors per trial: the measurement alone)")
    lines.append(" f[Hz]  visited  RMS(e)/floor  RMS(e_td)/floor")
    finals = [*trials[16:20], *unvisited]
    figures = [_over_floor(t) for t in finals]
    for t, (error, trend) in zip(finals, figures, strict=True):
        visited = "no" if t in unvisited else "yes"
        lines.append(f"{t.mean_step_frequency_hz:6.1f}  {visited:>7}  {error:12.2f}  "
                     f"{trend:15.3f}")
    print("\n" + "\n".join(lines))
    record_property("rms_trend_deviation_nm", [round(v * 1e9, 4) for v in rms_td])
    record_property("rms_error_nm", [round(v * 1e9, 3) for v in rms])
    record_property("noise_floor_nm", round(floor * 1e9, 4))
    record_property("final_over_floor", round(ratio, 3))

    assert rms_td[-1] < rms_td[0] / 5.0
    assert ratio < FLOOR_FACTOR, "\n".join(lines)
    assert [t.mean_step_frequency_hz for t in unvisited] == pytest.approx(UNVISITED_HZ)
    for error, trend in figures:
        assert error <= RMS_ERROR_FACTOR and trend <= RMS_TREND_FACTOR, "\n".join(lines)
    assert [h.trial_index for h in history] == list(range(20))
    assert history[-1].metrics is not None
    assert history[-1].metrics.rms_trend_deviation_m == pytest.approx(rms_td[-1], rel=1e-12)
