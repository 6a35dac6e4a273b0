"""The daemon runs a campaign under the unit's system call filter, W^X and no capabilities.

``tests/deploy/sandbox.py`` applies the kernel-level settings of ``deploy/piezo-ilc.service``
(NoNewPrivileges, empty capability sets, MemoryDenyWriteExecute through PR_SET_MDWE,
SystemCallFilter with SystemCallErrorNumber, RestrictAddressFamilies) and execs the
daemon; the simulated board runs in this process behind python-can-remote on 127.0.0.1
(as in tests/daemon/test_sigkill.py), so the learning worker processes, Zenoh, SQLite
and the CAN transport all run inside the filter.
"""

from __future__ import annotations

import ctypes.util
import json
import os
import shutil
import sqlite3
import subprocess
import sys
import time
from pathlib import Path

import pytest

from tests.conftest import free_tcp_port
from tests.daemon.test_sigkill import remote_board
from tests.deploy.notify import NotifiedProcess, parse_logfmt

REPO = Path(__file__).resolve().parents[2]
UNIT = REPO / "deploy" / "piezo-ilc.service"
SANDBOX = Path(__file__).with_name("sandbox.py")
TRIALS = 3
CAMPAIGN_TIMEOUT_S = 150.0


def _kernel_has_mdwe() -> bool:
    major, minor = (int(part) for part in os.uname().release.split(".")[:2])
    return (major, minor) >= (6, 3)


pytestmark = [
    pytest.mark.skipif(shutil.which("systemd-analyze") is None,
                       reason="systemd-analyze resolves the unit's syscall groups; not installed"),
    pytest.mark.skipif(ctypes.util.find_library("seccomp") is None,
                       reason="libseccomp is not installed"),
]
needs_mdwe = pytest.mark.skipif(
    not _kernel_has_mdwe(), reason="MemoryDenyWriteExecute is emulated with PR_SET_MDWE (6.3+)")

PROBE = """
import json, mmap, os, socket
status = dict(line.split(":\\t", 1) for line in open("/proc/self/status").read().splitlines()
              if ":\\t" in line)
out = {key: status[key].strip() for key in ("NoNewPrivs", "Seccomp", "CapEff", "CapBnd")}
def attempt(name, action):
    try:
        action()
        out[name] = "ok"
    except OSError as exc:
        out[name] = exc.errno
attempt("setaffinity", lambda: os.sched_setaffinity(0, os.sched_getaffinity(0)))
attempt("write_execute", lambda: mmap.mmap(-1, 4096, prot=7))  # READ | WRITE | EXEC
attempt("af_packet", lambda: socket.socket(socket.AF_PACKET, socket.SOCK_DGRAM).close())
attempt("af_inet", lambda: socket.socket(socket.AF_INET, socket.SOCK_STREAM).close())
print(json.dumps(out))
"""


def _probe(*prefix: str) -> dict[str, object]:
    result = subprocess.run([*prefix, sys.executable, "-c", PROBE], capture_output=True,
                            text=True, timeout=120, check=False)
    assert result.returncode == 0, result.stderr
    probed: dict[str, object] = json.loads(result.stdout)
    return probed


@needs_mdwe
def test_the_sandbox_applies_the_units_restrictions() -> None:
    outside = _probe()
    inside = _probe(sys.executable, str(SANDBOX), str(UNIT), "--")
    # Outside, each of these calls works (so the refusals inside are the sandbox's doing).
    assert outside["setaffinity"] == "ok" and outside["write_execute"] == "ok"
    assert inside["NoNewPrivs"] == "1" and inside["Seccomp"] == "2"
    assert inside["CapEff"] == inside["CapBnd"] == "0000000000000000"
    assert inside["setaffinity"] == 1  # EPERM: @resources denied, SystemCallErrorNumber=EPERM
    assert inside["write_execute"] == 13  # EACCES: MemoryDenyWriteExecute
    assert inside["af_packet"] == 1  # not in RestrictAddressFamilies
    assert inside["af_inet"] == "ok"


def _config(tmp_path: Path, port: int) -> Path:
    path = tmp_path / "daemon.toml"
    path.write_text(f"""
[ledger]
path = "{tmp_path / 'ledger.sqlite3'}"
[zenoh]
listen = ["tcp/127.0.0.1:{free_tcp_port()}"]
[[actuators]]
name = "x"
node_id = 1
fd = true
autostart = true
[actuators.bus]
interface = "remote"
channel = "127.0.0.1:{port}"
fd = true
log_path = "{tmp_path / 'can0.blf'}"
[actuators.campaign]
trials = {TRIALS}
step_frequencies_hz = [10.0]
cycles_per_trial = 5
settle_s = 0.05
""", encoding="utf-8")
    return path


def _applied_trials(ledger: Path) -> list[int]:
    try:
        with sqlite3.connect(f"file:{ledger}?mode=ro", uri=True, timeout=1.0) as db:
            return [row[0] for row in db.execute("SELECT verdict = 'learned' FROM trials")]
    except sqlite3.Error:  # not created yet, or locked for a moment
        return []


@needs_mdwe
@pytest.mark.timeout(300)
def test_a_campaign_runs_in_the_units_sandbox(tmp_path: Path) -> None:
    with remote_board() as (port, _channel, _board):
        command = [sys.executable, str(SANDBOX), str(UNIT), "--", sys.executable, "-m",
                   "piezo_ilc.service.cli.main", "daemon", "--config",
                   str(_config(tmp_path, port))]
        with NotifiedProcess(command, tmp_path / "notify", cwd=REPO, env=dict(os.environ),
                             ready_timeout_s=90.0) as run:
            assert run.ready["READY"] == "1"
            deadline = time.monotonic() + CAMPAIGN_TIMEOUT_S
            while len(_applied_trials(tmp_path / "ledger.sqlite3")) < TRIALS:
                assert run.alive(), run.stderr
                assert time.monotonic() < deadline, "the campaign did not finish"
                time.sleep(0.2)
            assert run.stop()["STOPPING"] == "1"
    err = run.stderr
    assert run.returncode == 0, err
    # Every trial was learned from (in a worker process, inside the same filter).
    assert _applied_trials(tmp_path / "ledger.sqlite3") == [1] * TRIALS
    records = [parse_logfmt(line) for line in err.splitlines()]
    assert [r for r in records if r["level"] in ("warning", "error")] == []
    assert (tmp_path / "can0.blf").stat().st_size > 0  # the recording was written


SOCKETCAN = """
import json, os, can
out = {}
try:
    os.sched_setaffinity(0, os.sched_getaffinity(0))
    out["filtered"] = False
except PermissionError:
    out["filtered"] = True
sender = can.Bus(interface="socketcan", channel="vcan0", fd=True)
receiver = can.Bus(interface="socketcan", channel="vcan0", fd=True)
sender.send(can.Message(arbitration_id=0x101, data=bytes(range(64)), is_fd=True,
                        is_extended_id=False))
sender.send(can.Message(arbitration_id=0x201, data=b"12345678", is_extended_id=False))
frames = [receiver.recv(10.0) for _ in range(2)]
out["frames"] = [[m.arbitration_id, len(m.data), m.is_fd] for m in frames if m is not None]
sender.shutdown()
receiver.shutdown()
print(json.dumps(out))
"""


@pytest.mark.vcan
@pytest.mark.timeout(600)
def test_socketcan_works_in_the_units_sandbox() -> None:
    # The vcan VM runs Linux 6.1 (no PR_SET_MDWE): everything else of the unit applies.
    mdwe = [] if _kernel_has_mdwe() else ["--no-mdwe"]
    result = subprocess.run(
        [sys.executable, str(SANDBOX), *mdwe, str(UNIT), "--", sys.executable, "-c", SOCKETCAN],
        capture_output=True, text=True, timeout=540, check=False)
    assert result.returncode == 0, result.stderr
    out = json.loads(result.stdout)
    assert out["filtered"] is True
    assert out["frames"] == [[0x101, 64, True], [0x201, 8, False]]
