"""The live view (`watch`, also shown by `demo`): rendering and the command against a daemon."""

from __future__ import annotations

import asyncio
import math
import time

from rich.console import Console

from piezo_ilc.service.api.models import AxisState, StatusPayload, TrialMetricsPayload, TrialPayload
from piezo_ilc.service.cli.watch_cmd import LiveView, bar, sparkline
from piezo_ilc.service.zenoh_api.server import OperatorSurface
from piezo_ilc.service.zenoh_api.settings import ZenohSettings
from tests.conftest import free_tcp_port
from tests.operator.fake_axis import FakeAxis
from tests.operator.rig import run_cli


def trial(index: int, rms_td: float) -> TrialPayload:
    return TrialPayload(
        actuator="x",
        campaign_id=1,
        trial_index=index,
        iteration=index,
        profile="constant",
        mean_step_frequency_hz=10.0,
        samples_received=100,
        samples_lost=0,
        metrics=TrialMetricsPayload(
            rms_error_m=2 * rms_td,
            rms_trend_deviation_m=rms_td,
            slope=0.0,
            max_abs_error_m=3 * rms_td,
            sample_count=100,
            alpha_coverage_rad=7.0,
        ),
        update_applied=True,
        time_unix_s=time.time(),
    )


def test_sparkline_and_bar() -> None:
    assert sparkline([1.0, 10.0, 100.0]) == "▁▅█"
    assert sparkline([5.0, math.nan, 5.0]) == "▁ ▁"
    assert sparkline([]) == ""
    assert bar(0.5, 4) == "██░░" and bar(2.0, 4) == "████" and bar(-1.0, 4) == "░░░░"


def test_live_view_shows_state_progress_trend_and_faults() -> None:
    view = LiveView()
    view.on_payload(
        StatusPayload(
            actuator="x",
            state=AxisState.FAULT,
            trial_index=4,
            trial_count=8,
            trial_progress=0.25,
            iteration=4,
            step_frequency_hz=21.0,
            faults=["board lost"],
            time_unix_s=time.time(),
        )
    )
    for index, rms in enumerate([1e-8, 5e-9, 2e-9]):
        view.on_payload(trial(index, rms))
    view.on_malformed("piezo/x/trial", ValueError("bad"))
    console = Console(record=True, width=200)
    console.print(view.render())
    text = console.export_text()
    assert "fault" in text and "5/8" in text and "21" in text and "board lost" in text
    assert "2.00" in text  # last RMS(e_td) in nm
    assert "█▅▁" in text  # falling trend
    assert "1 malformed payloads dropped" in text


async def test_watch_command_shows_a_running_daemon() -> None:
    port = free_tcp_port()
    surface = OperatorSurface({"x": FakeAxis("x")}, ZenohSettings(listen=[f"tcp/127.0.0.1:{port}"]))
    await surface.start()
    try:
        result = await run_cli("watch", "--duration", "1.5", "--connect", f"tcp/127.0.0.1:{port}")
    finally:
        await surface.close()
    assert result.returncode == 0, result.stderr
    assert "x" in result.stdout and "idle" in result.stdout
    await asyncio.sleep(0)
