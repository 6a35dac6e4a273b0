"""kill -9 of the daemon process mid-trial and mid-upload: restart resumes, nothing lost.

Arrangement: the daemon runs in its own process (``piezo-ilc daemon --config``) and reaches
the simulated board, which runs here in the test process, through python-can-remote: the
server is bound to 127.0.0.1 on a free port and bridges to an in-process virtual bus.
"""

from __future__ import annotations

import os
import signal
import sqlite3
import subprocess
import sys
import threading
import time
import uuid
from collections.abc import Callable, Iterator
from contextlib import contextmanager
from pathlib import Path

import can
import pytest
from can_remote.server import RemoteServer

from piezo_ilc.drivers.protocol.constants import BoardState, frame_id, isotp_ids
from piezo_ilc.service.learning import RateAwareState
from piezo_ilc.sim_bus.board import SimulatedBoard
from tests.conftest import free_tcp_port

REPO = Path(__file__).resolve().parents[2]
TRIALS = 6
PROCESS_DEADLINE_S = 90.0  # generous: the machine is shared, the daemon imports numpy etc.


class _RemoteServer(RemoteServer):  # type: ignore[misc]
    """python-can-remote's server, quiet about clients that vanish (we kill them)."""

    def handle_error(self, request: object, client_address: object) -> None:
        if not isinstance(sys.exc_info()[1], OSError):
            super().handle_error(request, client_address)


@contextmanager
def remote_board() -> Iterator[tuple[int, str, SimulatedBoard]]:
    """A simulated board on a virtual bus, served by python-can-remote on 127.0.0.1."""
    channel = f"sigkill-{uuid.uuid4().hex[:8]}"
    port = free_tcp_port()
    server = _RemoteServer(host="127.0.0.1", port=port, interface="virtual", channel=channel)
    serving = threading.Thread(target=server.serve_forever, name="can-remote", daemon=True)
    serving.start()
    bus = can.Bus(interface="virtual", channel=channel)
    board = SimulatedBoard(bus, node_id=1, fd=True, seed=2)
    board.start()
    try:
        yield port, channel, board
    finally:
        board.stop()
        server.shutdown()
        server.server_close()
        bus.shutdown()


def _write_config(tmp_path: Path, port: int) -> Path:
    path = tmp_path / "daemon.toml"
    path.write_text(f"""
zenoh_enabled = false
log_level = "INFO"
[ledger]
path = "{tmp_path / 'ledger.sqlite3'}"
[[actuators]]
name = "x"
node_id = 1
fd = true
autostart = true
[actuators.bus]
interface = "remote"
channel = "127.0.0.1:{port}"
fd = true
[actuators.campaign]
trials = {TRIALS}
step_frequencies_hz = [10.0, 17.0]
cycles_per_trial = 5
settle_s = 0.05
""", encoding="utf-8")
    return path


class DaemonProcess:
    def __init__(self, config: Path, log: Path) -> None:
        self.log = log
        self._log_file = log.open("ab")
        self.process = subprocess.Popen(
            [sys.executable, "-m", "piezo_ilc.service.cli.main", "daemon", "--config", str(config),
             "--no-zenoh"],
            cwd=REPO, stdout=self._log_file, stderr=subprocess.STDOUT,
        )

    def kill(self) -> None:
        os.kill(self.process.pid, signal.SIGKILL)
        self.process.wait(timeout=30)
        self._log_file.close()

    def terminate(self) -> int:
        self.process.send_signal(signal.SIGTERM)
        code = self.process.wait(timeout=60)
        self._log_file.close()
        return code

    def ensure_dead(self) -> None:
        if self.process.poll() is None:
            self.kill()


class Ledger:
    """Read-only look at the ledger file while the daemon writes it."""

    def __init__(self, path: Path) -> None:
        self.path = path

    def query(self, sql: str, *args: object) -> list[tuple[object, ...]]:
        if not self.path.exists():
            return []
        with sqlite3.connect(f"file:{self.path}?mode=ro", uri=True, timeout=10) as conn:
            try:
                return conn.execute(sql, args).fetchall()
            except sqlite3.OperationalError:
                return []  # schema not created yet

    def trials(self) -> list[tuple[int, int, int | None, int | None]]:
        rows = self.query("SELECT trial_index, iteration, ran_state_id, new_state_id "
                          "FROM trials ORDER BY id")
        return [(int(a), int(b), c, d) for a, b, c, d in rows]  # type: ignore[call-overload]

    def latest_state(self) -> tuple[int, int, str]:
        (row,) = self.query("SELECT id, iteration, state_json FROM learned_states "
                            "ORDER BY id DESC LIMIT 1")
        return int(row[0]), int(row[1]), str(row[2])  # type: ignore[call-overload]

    def check(self) -> None:
        assert self.query("PRAGMA integrity_check") == [("ok",)]


def _children(pid: int) -> list[int]:
    """Process ids whose parent is ``pid`` (Linux /proc)."""
    found = []
    for entry in Path("/proc").glob("[0-9]*/stat"):
        try:
            fields = entry.read_text().rsplit(")", 1)[1].split()
        except OSError:
            continue
        if int(fields[1]) == pid:
            found.append(int(entry.parent.name))
    return found


def _assert_exit(pids: list[int], timeout_s: float = 15.0) -> None:
    """The learning children of a killed daemon notice and exit (no orphans left)."""
    deadline = time.monotonic() + timeout_s
    alive = pids
    while alive and time.monotonic() < deadline:
        time.sleep(0.1)
        alive = [p for p in alive if Path(f"/proc/{p}").exists()
                 and "Z" not in Path(f"/proc/{p}/stat").read_text().rsplit(")", 1)[1][:3]]
    assert not alive, f"orphaned learning processes still running: {alive}"


def _wait(predicate: Callable[[], bool], what: str, process: DaemonProcess) -> None:
    deadline = time.monotonic() + PROCESS_DEADLINE_S
    while not predicate():
        if process.process.poll() is not None:
            raise AssertionError(f"daemon exited ({process.process.returncode}) waiting for "
                                 f"{what}:\n{process.log.read_text()[-3000:]}")
        if time.monotonic() > deadline:
            raise AssertionError(f"timed out waiting for {what}:\n"
                                 f"{process.log.read_text()[-3000:]}")
        time.sleep(0.01)


def _assert_consistent(ledger: Ledger) -> int:
    """Committed trials are contiguous and each learned exactly one iteration further."""
    ledger.check()
    trials = ledger.trials()
    assert [t[0] for t in trials] == list(range(len(trials)))
    assert [t[1] for t in trials] == list(range(len(trials)))
    state_id, iteration, state_json = ledger.latest_state()
    assert iteration == len(trials)
    assert RateAwareState.from_json(state_json).iteration == iteration  # decodes: not torn
    if trials:
        assert trials[-1][3] == state_id
    return len(trials)


@pytest.mark.slow  # > 20 s: CI runs it in the slow step (pytest -m slow)
@pytest.mark.timeout(300)
# the remote server's per-client thread reports the broken pipe of the killed daemon
@pytest.mark.filterwarnings("ignore::pytest.PytestUnhandledThreadExceptionWarning")
def test_sigkill_mid_trial_and_mid_upload(tmp_path: Path) -> None:
    ledger = Ledger(tmp_path / "ledger.sqlite3")
    log = tmp_path / "daemon.log"
    with remote_board() as (port, channel, board):
        config = _write_config(tmp_path, port)

        # 1. kill -9 in the middle of a trial
        first = DaemonProcess(config, log)
        try:
            _wait(lambda: len(ledger.trials()) >= 2 and board.state is BoardState.WALKING,
                  "a trial under way after two committed", first)
            orphans = _children(first.process.pid)
            first.kill()
        finally:
            first.ensure_dead()
        committed = _assert_consistent(ledger)
        assert 2 <= committed < TRIALS
        assert orphans  # the daemon learned in worker processes
        _assert_exit(orphans)
        deadline = time.monotonic() + 10.0
        while board.step_frequency_hz != 0.0 and time.monotonic() < deadline:
            time.sleep(0.01)
        assert board.step_frequency_hz == 0.0  # the board's watchdog stopped the motion

        # 2. restart, then kill -9 as soon as the host starts sending a table transfer
        uploads_before = len(ledger.query("SELECT id FROM table_sets"))
        state_before = ledger.latest_state()
        second: DaemonProcess | None = None
        killed = threading.Event()

        def kill_on_upload(msg: can.Message) -> None:
            if (second is not None and not killed.is_set()
                    and msg.arbitration_id == frame_id(isotp_ids(fd=True)[0], 1)):
                killed.set()
                os.kill(second.process.pid, signal.SIGKILL)

        # a second bus object on the board's channel: one notifier per bus object
        notifier = can.Notifier(can.Bus(interface="virtual", channel=channel), [kill_on_upload])
        # the board still holds the tables, which a restart would just select again (no
        # transfer to kill): a power cycle empties its banks, so the restart must upload
        board.reset()
        try:
            second = DaemonProcess(config, log)
            try:
                _wait(killed.is_set, "the first table-transfer frame", second)
                second.process.wait(timeout=30)
            finally:
                second.ensure_dead()
        finally:
            notifier.stop()
            notifier.bus.shutdown()
        assert second.process.returncode == -signal.SIGKILL
        assert _assert_consistent(ledger) == committed  # nothing lost, nothing half-written
        assert ledger.latest_state() == state_before
        # the interrupted upload left no table-set row (rows are written once activated)
        assert len(ledger.query("SELECT id FROM table_sets")) == uploads_before

        # 3. restart again: the campaign resumes from the last committed state and finishes
        third = DaemonProcess(config, log)
        try:
            _wait(lambda: "campaign finished" in log.read_text(), "the campaign to finish", third)
            assert ledger.query("SELECT status FROM campaigns") == [("finished",)]
            code = third.terminate()
        finally:
            third.ensure_dead()
        assert code == 0, log.read_text()[-3000:]

    total = _assert_consistent(ledger)
    assert total == TRIALS
    trials = ledger.trials()
    assert trials[committed][2] == state_before[0]  # resumed from the last committed state
    reuploaded = ledger.query("SELECT learned_state_id FROM table_sets WHERE id > ?",
                              uploads_before)
    assert (state_before[0],) in reuploaded  # and re-uploaded it
    kept_raw = ledger.query("SELECT COUNT(*) FROM raw_samples")
    assert kept_raw == [(TRIALS,)]
    print(f"\nkilled mid-trial after {committed} committed trials, then mid-upload of "
          f"state {state_before[0]} (iteration {state_before[1]}); resumed and finished "
          f"{total} trials, {len(reuploaded)} uploads after the restarts")
    text = log.read_text()
    assert "campaign finished" in text and "daemon stopped" in text

