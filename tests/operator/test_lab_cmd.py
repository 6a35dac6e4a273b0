"""`piezo-ilc lab` as a user runs it: the lab in one process, the CLI in others.

The acceptance of issue 20: from the repository, `piezo-ilc lab` on a free loopback port
(Zenoh and bus), then `watch`, `status`, `move x --to -20e-6`, `estop x`, `clear-fault x`
as subprocesses, each doing what docs/operator.md says (exit codes, the move in position
within the operation's tolerance judged from `status`, the e-stop latched until
`clear-fault`); SIGINT stops the lab with exit 0 and no process of it left.
And the two-process recipe: `piezo-ilc sim --serve-bus` and `piezo-ilc daemon` on its
loopback-only bus, the daemon talking to the board (a zero the board acks, its latched
e-stop and the clearing, reported over Zenoh).
"""

from __future__ import annotations

import json
import os
import queue
import signal
import subprocess
import sys
import threading
import time
from collections.abc import Iterator
from contextlib import contextmanager
from pathlib import Path
from typing import Any

import pytest

from piezo_ilc.service.cli.lab_cmd import READY_LINE
from piezo_ilc.service.config import OperationSettings
from tests.conftest import free_tcp_port
from tests.operator.rig import REPO

READY_TIMEOUT_S = 90.0  # the lab imports numpy, scipy, zenoh and starts a worker: 2 shared cores
CLI_TIMEOUT_S = 60.0
MOVE_TIMEOUT_S = 60.0  # 20 µm at the default bound takes ~1 s of board time
POLL_PAUSE_S = 2.0  # a 20 µm move takes ~1 s of board time: no need to poll faster
STOP_TIMEOUT_S = 30.0  # docs/deploy.md: a clean stop within TimeoutStopSec=30
TARGET_M = -20e-6
TOLERANCE_M = OperationSettings().position_tolerance_m


class Process:
    """A child process whose stdout lines are collected by a thread."""

    def __init__(self, argv: list[str]) -> None:
        self.popen = subprocess.Popen(
            [sys.executable, "-m", "piezo_ilc.service.cli.main", *argv], cwd=REPO,
            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
            env={**os.environ, "PYTHONUNBUFFERED": "1"},
        )
        self.lines: queue.Queue[str] = queue.Queue()
        self.seen: list[str] = []
        assert self.popen.stdout is not None
        self._reader = threading.Thread(
            target=self._read, args=(self.popen.stdout,), daemon=True
        )
        self._reader.start()

    def _read(self, stream: Any) -> None:
        for line in stream:
            self.lines.put(line.rstrip("\n"))

    def wait_for_line(self, prefix: str, timeout_s: float) -> str:
        deadline = time.monotonic() + timeout_s
        while time.monotonic() < deadline:
            try:
                line = self.lines.get(timeout=0.2)
            except queue.Empty:
                if self.popen.poll() is not None:
                    break
                continue
            self.seen.append(line)
            if line.startswith(prefix):
                return line
        stderr = self.popen.stderr.read() if self.popen.poll() is not None and \
            self.popen.stderr is not None else ""
        raise AssertionError(f"no line {prefix!r} in {timeout_s} s: {self.seen} {stderr[-2000:]}")

    def rest_of_output(self) -> list[str]:
        self._reader.join(5)
        while not self.lines.empty():
            self.seen.append(self.lines.get())
        return self.seen

    def stop(self) -> None:
        if self.popen.poll() is None:
            self.popen.terminate()
            try:
                self.popen.wait(STOP_TIMEOUT_S)
            except subprocess.TimeoutExpired:
                self.popen.kill()
                self.popen.wait(STOP_TIMEOUT_S)


@contextmanager
def started(argv: list[str], ready: str) -> Iterator[Process]:
    process = Process(argv)
    try:
        process.wait_for_line(ready, READY_TIMEOUT_S)
        yield process
    finally:
        process.stop()


def cli(*argv: str) -> subprocess.CompletedProcess[str]:
    return subprocess.run(
        [sys.executable, "-m", "piezo_ilc.service.cli.main", *argv], cwd=REPO,
        capture_output=True, text=True, timeout=CLI_TIMEOUT_S, check=False,
    )


def status_of(actuator: str, connect: list[str]) -> dict[str, Any]:
    result = cli("status", actuator, "--json", *connect)
    assert result.returncode == 0, result.stderr
    payload: dict[str, Any] = json.loads(result.stdout)
    return payload


def wait_for_status(actuator: str, connect: list[str], what: str, predicate: Any) -> dict[str, Any]:
    """Poll `status --json` until ``predicate``; each poll is a Python process that takes
    CPU from the lab on two shared cores, hence the pause before and between polls."""
    deadline = time.monotonic() + MOVE_TIMEOUT_S
    while True:
        time.sleep(POLL_PAUSE_S)
        status = status_of(actuator, connect)
        if predicate(status):
            return status
        if time.monotonic() > deadline:
            raise AssertionError(f"no {what} within {MOVE_TIMEOUT_S} s: {status}")


def wait_until_up(actuator: str, connect: list[str], process: Process) -> dict[str, Any]:
    """The first status of ``actuator`` once its daemon answers (exit 3 until then)."""
    deadline = time.monotonic() + READY_TIMEOUT_S
    while True:
        result = cli("status", actuator, "--json", *connect)
        if result.returncode == 0:
            payload: dict[str, Any] = json.loads(result.stdout)
            return payload
        assert result.returncode == 3, result.stderr
        assert process.popen.poll() is None, "the daemon exited"
        assert time.monotonic() < deadline, f"no daemon in {READY_TIMEOUT_S} s: {result.stderr}"
        time.sleep(0.5)


def descendants(pid: int) -> set[int]:
    """Every live process below ``pid`` (from /proc: worker processes of the daemon)."""
    children: dict[int, list[int]] = {}
    for entry in Path("/proc").iterdir():
        if not entry.name.isdigit():
            continue
        try:
            stat = (entry / "stat").read_text()
        except OSError:
            continue
        parent = int(stat.rsplit(")", 1)[1].split()[1])
        children.setdefault(parent, []).append(int(entry.name))
    found: set[int] = set()
    todo = [pid]
    while todo:
        for child in children.get(todo.pop(), []):
            found.add(child)
            todo.append(child)
    return found


def alive(pid: int) -> bool:
    try:
        stat = Path(f"/proc/{pid}/stat").read_text()
    except OSError:
        return False
    return stat.rsplit(")", 1)[1].split()[0] != "Z"


@pytest.mark.slow
@pytest.mark.timeout(600)
def test_lab_then_the_documented_commands(tmp_path: Path) -> None:
    port = free_tcp_port()
    endpoint = f"tcp/127.0.0.1:{port}"
    connect = ["--connect", endpoint]
    lab = Process(["lab", "--listen", endpoint, "--bus-port", "0",
                   "--ledger", str(tmp_path / "ledger.sqlite3")])
    try:
        lab.wait_for_line(READY_LINE, READY_TIMEOUT_S)
        hints = lab.wait_for_line("Ctrl-C", 10)
        assert hints and any(f"move x --to -20e-6 --connect {endpoint}" in s for s in lab.seen)

        watch = cli("watch", "--duration", "3", *connect)
        assert watch.returncode == 0, watch.stderr
        assert any(line.split()[:2] == ["x", "idle"] for line in watch.stdout.splitlines()), \
            watch.stdout  # the actuator's row: name and state

        status = cli("status", *connect)
        assert status.returncode == 0 and status.stdout.startswith("x: idle"), status

        move = cli("move", "x", "--to", "-20e-6", *connect)  # negative, without "="
        assert move.returncode == 0, move.stderr
        assert "move accepted" in move.stdout
        reached = wait_for_status(
            "x", connect, "in position",
            lambda s: s["in_position"] and s["target_position_m"] == pytest.approx(TARGET_M),
        )
        assert abs(reached["position_m"] - TARGET_M) <= TOLERANCE_M, reached
        human = cli("status", "x", *connect)
        assert "in position" in human.stdout, human.stdout

        estop = cli("estop", "x", *connect)
        assert estop.returncode == 0 and "estop accepted" in estop.stdout, estop
        latched = status_of("x", connect)
        assert latched["state"] == "fault", latched
        refused = cli("move", "x", "--to", "0", *connect)  # latched: refused with a reason
        assert refused.returncode == 1, refused
        assert "latched" in refused.stderr and refused.stderr.count("refused") == 1, refused
        assert status_of("x", connect)["state"] == "fault"

        cleared = cli("clear-fault", "x", *connect)
        assert cleared.returncode == 0 and "clear_fault accepted" in cleared.stdout, cleared
        after = status_of("x", connect)
        assert after["state"] == "idle" and after["faults"] == [], after

        family = descendants(lab.popen.pid)
        lab.popen.send_signal(signal.SIGINT)
        assert lab.popen.wait(STOP_TIMEOUT_S) == 0, lab.popen.stderr
        output = lab.rest_of_output()
        assert any(line.startswith("piezo-ilc lab stopped") for line in output), output
        deadline = time.monotonic() + 10
        while any(alive(p) for p in family) and time.monotonic() < deadline:
            time.sleep(0.2)
        assert [p for p in family if alive(p)] == []
    finally:
        lab.stop()


def _two_process_config(tmp_path: Path, extra: str = "") -> tuple[int, str, Path]:
    """(bus port, Zenoh endpoint, daemon.toml) of the two-process recipe: one board, FD,
    on the bus `sim --serve-bus` serves (free loopback ports)."""
    bus_port = free_tcp_port()
    endpoint = f"tcp/127.0.0.1:{free_tcp_port()}"
    config = tmp_path / "daemon.toml"
    config.write_text(f"""
log_level = "WARNING"
[ledger]
path = "{tmp_path / 'ledger.sqlite3'}"
[zenoh]
listen = ["{endpoint}"]
[[actuators]]
name = "x"
node_id = 1
fd = true
[actuators.bus]
interface = "remote"
channel = "ws://127.0.0.1:{bus_port}/"
fd = true
{extra}""")
    return bus_port, endpoint, config


@pytest.mark.slow
@pytest.mark.timeout(600)
def test_sim_and_daemon_as_two_processes_on_a_loopback_bus(tmp_path: Path) -> None:
    """The recipe of docs/operator.md, "Two processes": sim serves the bus, daemon joins."""
    bus_port, endpoint, config = _two_process_config(tmp_path)
    channel = f"ws://127.0.0.1:{bus_port}/"
    with started(["sim", "--serve-bus", str(bus_port), "--node-id", "1", "--fd"],
                 "sim board ready") as sim:
        assert any(f"channel {channel}" in line for line in sim.seen), sim.seen
        daemon = Process(["daemon", "--config", str(config)])  # logs on stderr only
        try:
            connect = ["--connect", endpoint]
            status = wait_until_up("x", connect, daemon)
            assert status["state"] == "idle" and status["faults"] == [], status
            # The board's own word, relayed by the daemon: zero is acked by the board (exit
            # 0, else "zero failed"); the e-stop latched on the board ("board: ESTOP", from
            # its heartbeat), then cleared there by clear-fault.
            zero = cli("zero", "x", *connect)
            assert zero.returncode == 0 and "zero accepted" in zero.stdout, zero
            estop = cli("estop", "x", *connect)
            assert estop.returncode == 0, estop.stderr
            wait_for_status("x", connect, "the board's latched e-stop",
                            lambda s: "board: ESTOP" in s["faults"])
            cleared = cli("clear-fault", "x", *connect)
            assert cleared.returncode == 0, cleared.stderr
            after = wait_for_status("x", connect, "the fault cleared",
                                    lambda s: s["state"] == "idle" and not s["faults"])
            assert after["reason"] == "board faults cleared by operator", after
            daemon.popen.send_signal(signal.SIGTERM)
            assert daemon.popen.wait(STOP_TIMEOUT_S) == 0
        finally:
            daemon.stop()
        sim.popen.send_signal(signal.SIGTERM)
        assert sim.popen.wait(STOP_TIMEOUT_S) == 0


@pytest.mark.slow
@pytest.mark.timeout(600)
def test_sigstop_of_the_daemon_mid_jog_is_the_boards_controlled_stop(tmp_path: Path) -> None:
    """A host stall longer than the lead, for real: the daemon process stopped (SIGSTOP)
    for 1.5 s while the board, in its own process, walks a jog. The board ramps down on
    its own (UNDERRUN), the status names it after SIGCONT, and the daemon goes on."""
    bus_port, endpoint, config = _two_process_config(tmp_path, """
[actuators.operation]
learning = false
following_error_limit_m = 5e-6
""")
    with started(["sim", "--serve-bus", str(bus_port), "--node-id", "1", "--fd"],
                 "sim board ready") as sim:
        daemon = Process(["daemon", "--config", str(config)])
        try:
            connect = ["--connect", endpoint]
            wait_until_up("x", connect, daemon)
            jog = cli("jog", "x", "--velocity", "5e-6", *connect)
            assert jog.returncode == 0, jog.stderr
            wait_for_status("x", connect, "jogging",
                            lambda s: s["state"] == "jogging" and abs(s["step_frequency_hz"]) > 1)
            daemon.popen.send_signal(signal.SIGSTOP)
            time.sleep(1.5)  # six times the 0.25 s lead
            daemon.popen.send_signal(signal.SIGCONT)
            stopped = wait_for_status(
                "x", connect, "the board's own stop named",
                lambda s: s["reason"] is not None and "stopped on its own" in s["reason"])
            assert "underrun" in stopped["reason"], stopped
            assert "board: UNDERRUN" in stopped["faults"], stopped
            assert stopped["state"] != "fault", stopped
            hold = cli("hold", "x", *connect)
            assert hold.returncode == 0, hold.stderr
            wait_for_status("x", connect, "holding again", lambda s: s["state"] == "holding")
            daemon.popen.send_signal(signal.SIGTERM)
            assert daemon.popen.wait(STOP_TIMEOUT_S) == 0
        finally:
            daemon.stop()
        sim.popen.send_signal(signal.SIGTERM)
        assert sim.popen.wait(STOP_TIMEOUT_S) == 0
