"""`piezo-ilc demo`: a shortened campaign in the default suite, the full one as slow."""

from __future__ import annotations

import asyncio
import os
import signal
import socket
import subprocess
import sys
import time
from pathlib import Path

import pytest

from piezo_ilc.service.api.models import AxisState, StatusPayload
from piezo_ilc.service.cli.demo_cmd import (
    PAUSE_GRACE_S,
    TERMS,
    demo_config,
    entry_point,
    follow,
    stop_lines,
    watch_command,
)
from piezo_ilc.service.cli.main import build_parser, main
from piezo_ilc.service.cli.watch_cmd import LiveView
from piezo_ilc.service.report import load_report_data
from piezo_ilc.service.zenoh_api.endpoints import DEFAULT_ENDPOINT
from tests.conftest import free_tcp_port
from tests.operator.rig import REPO

PNG_MAGIC = b"\x89PNG\r\n\x1a\n"


def _cli(*argv: str) -> list[str]:
    return [sys.executable, "-m", "piezo_ilc.service.cli.main", *argv]


def test_the_demo_serves_the_documented_default_endpoint(tmp_path: Path) -> None:
    args = build_parser().parse_args(["demo"])
    assert args.listen == DEFAULT_ENDPOINT == "tcp/127.0.0.1:7447"
    config = demo_config(tmp_path, "piezo-demo-test", args)
    assert config.zenoh.listen == ["tcp/127.0.0.1:7447"]
    command = entry_point()
    assert watch_command(args.listen) == f"{command} watch"  # what watch uses without flags
    assert build_parser().parse_args(["watch"]).connect is None  # -> the default endpoint
    other = "tcp/127.0.0.1:7500"
    assert watch_command(other) == f"{command} watch --connect {other}"


def test_the_watch_command_names_the_entry_point_by_path_when_path_lacks_it(
    monkeypatch: pytest.MonkeyPatch,
) -> None:
    beside = Path(sys.executable).with_name("piezo-ilc")
    assert beside.exists(), "the test runs in the venv that installed piezo-ilc"
    monkeypatch.setenv("PATH", "/nonexistent")
    assert watch_command(DEFAULT_ENDPOINT) == f"{beside} watch"
    # what it prints runs from a shell whose PATH lacks the venv
    run = subprocess.run([entry_point(), "--version"], capture_output=True,
                         text=True, timeout=60, env={**os.environ, "PATH": "/nonexistent"})
    assert run.returncode == 0 and run.stdout.startswith("piezo-ilc "), run.stderr
    monkeypatch.setenv("PATH", str(beside.parent))
    assert watch_command(DEFAULT_ENDPOINT) == "piezo-ilc watch"


class _PausingAxis:
    """An axis that runs a moment, then pauses for good (the divergence guard)."""

    def __init__(self, then: AxisState, reason: str) -> None:
        self.state, self.reason, self._then = AxisState.RUNNING, None, then
        self._reason = reason

    def pause(self) -> None:
        self.state, self.reason = self._then, self._reason

    def status(self) -> StatusPayload:
        return StatusPayload(actuator="x", state=self.state, reason=self.reason,
                             faults=["board: watchdog"] if self.state is AxisState.FAULT
                             else [], time_unix_s=0.0)


@pytest.mark.parametrize(("state", "outcome"), [(AxisState.PAUSED, "paused"),
                                                (AxisState.FAULT, "fault")])
async def test_a_pause_or_fault_ends_the_follow_within_the_grace_and_says_what_to_do(
    state: AxisState, outcome: str, capsys: pytest.CaptureFixture[str],
) -> None:
    from rich.console import Console

    axis = _PausingAxis(state, "divergence guard: RMS(e_td) grew 3 trials running")
    loop = asyncio.get_running_loop()
    loop.call_later(0.5, axis.pause)
    began = loop.time()
    # the demo's own 600 s limit stays: only the pause may end it early
    done = await asyncio.wait_for(
        follow(LiveView(), axis, Console(width=80), False, asyncio.Event(), 20),
        timeout=PAUSE_GRACE_S + 30)
    waited = loop.time() - began
    print(f"{outcome}: follow returned {waited:.2f} s after start (grace {PAUSE_GRACE_S} s)")
    assert done == outcome
    if outcome == "fault":
        assert waited < PAUSE_GRACE_S  # a fault needs no grace
    lines = stop_lines(done, axis)
    assert lines[0] == f"the demo stops: the campaign is {outcome}: divergence guard: " \
        "RMS(e_td) grew 3 trials running"
    assert lines[-1].startswith("what to do now: run the demo again (the machine looks too")
    assert all(len(line) <= 200 for line in lines)


def test_the_summary_defines_its_terms_in_one_line_of_80_columns() -> None:
    assert len(TERMS) <= 80 and "e_td" in TERMS and "\n" not in TERMS


def test_a_taken_endpoint_is_a_clear_message(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    with socket.socket() as holder:
        holder.bind(("127.0.0.1", 0))
        holder.listen()
        endpoint = f"tcp/127.0.0.1:{holder.getsockname()[1]}"
        code = main(["demo", "--out", str(tmp_path), "--listen", endpoint])
    printed = capsys.readouterr().out
    assert code == 2
    assert f"{endpoint} is already in use" in printed and "--listen" in printed


@pytest.mark.timeout(240)
async def test_short_demo_learns_records_and_is_watched_from_another_process(
    tmp_path: Path,
) -> None:
    out = tmp_path / "run"
    endpoint = f"tcp/127.0.0.1:{free_tcp_port()}"
    recording = tmp_path / "bus.asc"
    # Started first: watch waits for the demo's daemon, with the same flag as the demo.
    watch = await asyncio.create_subprocess_exec(
        *_cli("watch", "--duration", "25", "--connect", endpoint),
        cwd=REPO,
        stdout=asyncio.subprocess.PIPE,
        stderr=asyncio.subprocess.PIPE,
        env={**os.environ, "COLUMNS": "80"},
    )
    early = b""
    try:
        # The demo starts once watch says it waits (a loaded machine starts it slowly).
        assert watch.stderr is not None
        async with asyncio.timeout(90):
            while b"waiting" not in early:
                line = await watch.stderr.readline()
                assert line, f"watch ended before it waited: {early!r}"
                early += line
        demo = await asyncio.to_thread(
            subprocess.run,
            _cli(
                "demo",
                "--out",
                str(out),
                "--trials",
                "3",
                "--frequencies",
                "10,21",
                "--listen",
                endpoint,
                "--record",
                str(recording),
            ),
            cwd=REPO,
            capture_output=True,
            text=True,
            timeout=200,
        )
        watched, later_errors = await asyncio.wait_for(watch.communicate(), 60)
        watch_errors = early + later_errors
    finally:
        if watch.returncode is None:
            watch.kill()
            await watch.wait()
    printed = demo.stdout
    assert demo.returncode == 0, printed + demo.stderr
    lines = printed.splitlines()
    # Without a terminal and without --no-live: one progress line per trial, with units.
    progress = [line for line in lines if line.startswith("trial ") and "/3" in line]
    assert len(progress) == 3 and all(" nm" in line and " Hz" in line for line in progress)
    assert f"  Zenoh: {endpoint}" in lines  # one line, not wrapped
    assert (f"  watch it from another terminal: {entry_point()} watch --connect {endpoint}"
            in lines)
    assert f"report: {out / 'report.png'}" in printed
    assert "trial messages received over Zenoh: 3 (malformed: 0)" in printed
    assert "per step frequency" in printed and "RMS(e) [nm]" in printed
    assert (out / "report.png").read_bytes()[:8] == PNG_MAGIC
    data = load_report_data(out / "ledger.sqlite3")
    assert data.trial_numbers == [1, 2, 3]  # as the progress lines count
    assert TERMS in lines
    # 80 columns, but a path is printed whole (to be copied)
    assert [x for x in lines if len(x) > 80 and "/" not in x] == []
    assert recording.stat().st_size > 10_000, "the bus was not recorded"
    assert watch.returncode == 0, watch_errors.decode()
    assert "waiting" in watch_errors.decode()  # it was up before the demo
    assert " x " in watched.decode() or "\nx " in watched.decode(), watched.decode()


@pytest.mark.timeout(240)
def test_sigterm_stops_the_demo_cleanly(tmp_path: Path) -> None:
    demo = subprocess.Popen(
        _cli("demo", "--out", str(tmp_path), "--listen", f"tcp/127.0.0.1:{free_tcp_port()}"),
        cwd=REPO,
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
        text=True,
    )
    try:
        assert demo.stdout is not None
        for line in demo.stdout:  # progress lines arrive without a terminal
            if line.startswith("trial 1/"):
                break
        demo.send_signal(signal.SIGTERM)
        rest, errors = demo.communicate(timeout=120)
    finally:
        if demo.poll() is None:
            demo.kill()
            demo.wait()
    assert demo.returncode == 128 + signal.SIGTERM, errors
    assert "SIGTERM: stopping the demo cleanly" in rest
    assert "report:" in rest  # the trials so far are still reported
    assert "leaked semaphore" not in errors and "Traceback" not in errors, errors


@pytest.mark.timeout(240)
def test_a_paused_campaign_ends_the_demo_at_once_with_what_to_do(tmp_path: Path) -> None:
    """A pause it cannot lift (here the operator's, from another process) ends the demo
    within seconds, exit 1, with the reason and what to do; the report is still written."""
    endpoint = f"tcp/127.0.0.1:{free_tcp_port()}"
    demo = subprocess.Popen(_cli("demo", "--out", str(tmp_path), "--listen", endpoint),
                            cwd=REPO, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    try:
        assert demo.stdout is not None
        seen = []
        for line in demo.stdout:
            seen.append(line)
            if line.startswith("trial 1/"):
                break
        pause = subprocess.run(_cli("pause", "x", "--connect", endpoint), cwd=REPO,
                               capture_output=True, text=True, timeout=120)
        assert pause.returncode == 0, pause.stderr
        paused_at = time.monotonic()
        rest, errors = demo.communicate(timeout=180)
        ended_after = time.monotonic() - paused_at
    finally:
        if demo.poll() is None:
            demo.kill()
            demo.wait()
    print(f"demo ended {ended_after:.1f} s after the pause was accepted "
          f"(grace {PAUSE_GRACE_S} s, then the report)")
    assert demo.returncode == 1, rest + errors
    assert "the demo stops: the campaign is paused" in rest, rest
    assert "what to do now: run the demo again" in rest and "resume x" in rest, rest
    assert "report:" in rest  # the trials so far
    assert "Traceback" not in errors, errors


@pytest.mark.slow
@pytest.mark.timeout(900)
def test_full_demo_from_the_command_line(tmp_path: Path) -> None:
    """The README's first command: the default campaign, report in runs/demo-<time>/."""
    result = subprocess.run(
        _cli("demo", "--no-live", "--listen", f"tcp/127.0.0.1:{free_tcp_port()}"),
        cwd=tmp_path,
        capture_output=True,
        text=True,
        timeout=840,
        env={**os.environ, "PYTHONPATH": str(REPO)},
    )
    took = [line for line in result.stdout.splitlines() if line.startswith("demo took ")]
    print(f"{took} (load {os.getloadavg()[0]:.1f})")  # the time docs/operator.md quotes
    assert result.returncode == 0, result.stdout[-3000:] + result.stderr[-3000:]
    reports = list((tmp_path / "runs").glob("demo-*/report.png"))
    assert len(reports) == 1 and reports[0].read_bytes()[:8] == PNG_MAGIC
    data = load_report_data(reports[0].with_name("ledger.sqlite3"))
    assert len(data.trial_numbers) == 20
    # the campaign's raw samples survive the operating phase's windows: (b)-(d) are drawn
    assert [s.index for s in data.series] == [1, 11, 20]
    first, last = data.rms_trend_deviation[0], data.rms_trend_deviation[-4:].max()
    assert last < first / 3, (first, last)
