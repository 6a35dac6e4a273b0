"""The live view (`watch`, also shown by `demo`): rendering and the command against a daemon."""

from __future__ import annotations

import asyncio
import math
import sys
import time

from rich.console import Console

from piezo_ilc.service.api.models import (
    AxisState,
    HistoryEntry,
    StatusPayload,
    TrialMetricsPayload,
    TrialPayload,
)
from piezo_ilc.service.cli.watch_cmd import LiveView, bar, sparkline
from piezo_ilc.service.report import group_by_frequency
from piezo_ilc.service.zenoh_api.server import OperatorSurface
from piezo_ilc.service.zenoh_api.settings import ZenohSettings
from tests.conftest import free_tcp_port
from tests.operator.fake_axis import FakeAxis
from tests.operator.rig import REPO

HEADERS = (
    "actuator",
    "state",
    "campaign",
    "trial",
    "f_α [Hz]",
    "iter",
    "trials",
    "RMS(e) [nm]",
    "RMS(e_td) [nm]",
    "e_td trend",
)


def trial(
    index: int, rms_td: float, frequency_hz: float = 10.0, actuator: str = "x",
    kind: str = "campaign", run: str | None = None,
) -> TrialPayload:
    return TrialPayload(
        actuator=actuator,
        campaign_id=1 if kind == "campaign" else None,
        kind=kind,
        **({} if run is None else {"daemon_run_id": run,
                                   "daemon_started_unix_s": float(ord(run[0]))}),
        trial_index=index,
        iteration=index,
        profile="constant",
        mean_step_frequency_hz=frequency_hz,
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


def rendered(view: LiveView, width: int = 80) -> str:
    console = Console(record=True, width=width)
    console.print(view.render())
    return console.export_text()


def test_sparkline_and_bar() -> None:
    assert sparkline([1.0, 10.0, 100.0]) == "▁▅█"
    assert sparkline([5.0, math.nan, 5.0]) == "▁ ▁"
    assert sparkline([]) == ""
    assert bar(0.5, 4) == "██░░" and bar(2.0, 4) == "████" and bar(-1.0, 4) == "░░░░"


def test_trials_are_grouped_by_step_frequency() -> None:
    groups = group_by_frequency(
        [1.0, 10.0, 1.0004, 21.0], [5.0, 2.0, 4.0, 1.0], [3.0, 2.0, 1.0, 0.5]
    )
    assert [round(g.frequency_hz, 3) for g in groups] == [1.0, 10.0, 21.0]
    assert groups[0].trials == 2 and groups[0].last_rms_error_m == 4.0
    assert (
        groups[0].first_rms_trend_deviation_m == 3.0 and groups[0].last_rms_trend_deviation_m == 1.0
    )


def test_live_view_shows_state_progress_rms_per_frequency_and_faults_in_80_columns() -> None:
    view = LiveView()
    view.on_alive("x", True)
    view.on_payload(
        StatusPayload(
            actuator="x",
            state=AxisState.FAULT,
            trial_index=4,
            trial_count=8,
            trial_progress=0.25,
            iteration=4,
            step_frequency_hz=21.0,
            faults=["board lost \x1b[2J"],
            time_unix_s=time.time(),
        )
    )
    for index, (rms, frequency) in enumerate(
        [(1e-8, 1.0), (5e-9, 10.0), (4e-9, 1.0), (2e-9, 10.0)]
    ):
        view.on_payload(trial(index, rms, frequency))
    view.on_malformed("piezo/x/trial", ValueError("bad"))
    text = rendered(view)
    assert all(len(line) <= 80 for line in text.splitlines()), text
    for header in HEADERS:
        assert header in text, (header, text)  # not cut at 80 columns
    assert "fault" in text and "5/8" in text and "21" in text and "board lost" in text
    assert "\x1b" not in text and "\\x1b[2J" in text
    rows = [line.split() for line in text.splitlines() if line.split()[:1] == ["x"]]
    by_frequency = {row[1]: row for row in rows if len(row) >= 5 and row[1] in ("1", "10")}
    assert by_frequency["1"][3:5] == ["8.00", "4.00"]  # RMS(e), RMS(e_td) in nm, latest at 1 Hz
    assert by_frequency["10"][3:5] == ["4.00", "2.00"]
    assert "1 malformed payloads dropped" in text
    assert "x: what to do now: `piezo-ilc clear-fault x`, then `start x`" in text


def test_live_view_shows_position_and_summarises_operation_windows_in_one_row() -> None:
    view = LiveView()
    view.on_alive("x", True)
    view.on_payload(StatusPayload(
        actuator="x", state=AxisState.HOLDING, position_m=-19.9876e-6,
        target_position_m=-20e-6, in_position=True, time_unix_s=time.time()))
    for index in range(3):
        view.on_payload(trial(index, 2e-9, 10.0))
    for index in range(40):  # a window per f_α of a move: 17.2, 17.3, … Hz
        view.on_payload(trial(index, 1e-9 * (1 + index % 3), 17.2 + 0.1 * index,
                              kind="operation"))
    text = rendered(view)
    assert all(len(line) <= 80 for line in text.splitlines()), text
    for header in ("position [µm]", "target [µm]", "in position"):
        assert header in text, (header, text)
    position_row = next(line.split() for line in text.splitlines()
                        if line.split()[:2] == ["x", "-19.988"])
    assert position_row == ["x", "-19.988", "-20.000", "yes"]
    rows = [line.split() for line in text.splitlines() if line.split()[:1] == ["x"]]
    assert ["x", "17.2–21.1", "40", "2.00", "1.00", "operation"] in rows, text
    assert ["x", "10", "3", "4.00", "2.00", "▁▁▁"] in rows, text
    assert len(text.splitlines()) < 20, text  # one row for all the windows


def test_a_restarted_daemons_trials_are_kept_apart_from_the_earlier_run() -> None:
    view = LiveView()
    view.on_alive("x", True)
    for index in range(4):
        view.on_payload(trial(index, 8e-9, 10.0, run="aaaa"))
    assert " 4 " in rendered(view)
    # the same actuator name, a new daemon (its ledger numbers campaigns from 1 again)
    view.on_payload(trial(0, 3e-9, 10.0, run="bbbb"))
    text = rendered(view)
    rows = [line.split() for line in text.splitlines() if line.split()[:2] == ["x", "10"]]
    assert rows and rows[0][2:5] == ["1", "6.00", "3.00"], text  # one trial, this run's
    assert "earlier daemon runs kept apart: 4 trials" in text and "8.00 nm" in text, text
    view.on_payload(trial(4, 1e-9, 10.0, run="aaaa"))  # a late one of the earlier run
    assert rendered(view) == text
    assert view.unseeded() == ["x"]  # the new run's history is fetched again
    # its history: the earlier run's trials in the same ledger are summarised, not merged
    old = HistoryEntry(**{**trial(1, 9e-9).model_dump(exclude={
        "schema_version", "actuator", "daemon_run_id", "daemon_started_unix_s"}),
        "time_unix_s": -1.0})
    view.seed_history("x", [old])
    text = rendered(view)
    rows = [line.split() for line in text.splitlines() if line.split()[:2] == ["x", "10"]]
    assert rows[0][2] == "1" and "earlier daemon runs kept apart: 5 trials" in text, text


def test_an_actuator_whose_token_goes_is_shown_gone() -> None:
    now = [100.0]
    view = LiveView(clock=lambda: now[0])
    view.on_alive("x", True)
    view.on_payload(StatusPayload(actuator="x", state=AxisState.RUNNING, time_unix_s=0.0))
    assert "running" in rendered(view)
    view.on_alive("x", False)
    now[0] += 12
    text = rendered(view)
    assert "gone" in text and "running" not in text and "lost 12 s ago" in text
    view.on_alive("x", True)
    assert "gone" not in rendered(view)


async def _watch_process(*argv: str) -> asyncio.subprocess.Process:
    return await asyncio.create_subprocess_exec(
        sys.executable,
        "-m",
        "piezo_ilc.service.cli.main",
        "watch",
        *argv,
        cwd=REPO,
        stdout=asyncio.subprocess.PIPE,
        stderr=asyncio.subprocess.PIPE,
    )


async def test_watch_waits_for_a_daemon_then_marks_it_gone_when_it_stops() -> None:
    port = free_tcp_port()
    endpoint = f"tcp/127.0.0.1:{port}"
    watch = await _watch_process("--duration", "14", "--connect", endpoint)
    try:
        await asyncio.sleep(4.0)  # longer than the old 3 s give-up: nothing listens yet
        assert watch.returncode is None, "watch gave up instead of waiting"
        surface = OperatorSurface({"x": FakeAxis("x")}, ZenohSettings(listen=[endpoint]))
        await surface.start()
        await asyncio.sleep(5.0)
        await surface.close()
        stdout, stderr = await asyncio.wait_for(watch.communicate(), 60)
    finally:
        if watch.returncode is None:
            watch.kill()
            await watch.wait()
    text, errors = stdout.decode(), stderr.decode()
    assert watch.returncode == 0, errors
    assert "waiting" in errors
    assert "x" in text and "gone" in text and "liveliness lost" in text, text


async def test_watch_gives_up_after_its_duration_without_a_daemon() -> None:
    watch = await _watch_process("--duration", "2", "--connect", f"tcp/127.0.0.1:{free_tcp_port()}")
    _, stderr = await asyncio.wait_for(watch.communicate(), 60)
    assert watch.returncode == 3 and "no daemon came up" in stderr.decode()
