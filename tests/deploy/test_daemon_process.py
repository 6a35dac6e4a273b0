"""`piezo-ilc daemon` as systemd runs it: readiness notification and structured log lines."""

from __future__ import annotations

import json
import logging
import os
import sys
import uuid
from pathlib import Path

import pytest

from piezo_ilc.service.cli.daemon_cmd import sd_notify
from tests.conftest import free_tcp_port
from tests.deploy.notify import FakeNotifySocket, NotifiedProcess, parse_logfmt

REPO = Path(__file__).resolve().parents[2]
START_TIMEOUT_S = 90.0  # a cold start imports numpy, scipy, zenoh on a shared machine


def daemon_config(tmp_path: Path, log_format: str, zenoh: bool = True) -> Path:
    path = tmp_path / "daemon.toml"
    path.write_text(
        f'log_format = "{log_format}"\nzenoh_enabled = {"true" if zenoh else "false"}\n'
        f'[ledger]\npath = "{tmp_path / "ledger.sqlite3"}"\n'
        f'[zenoh]\nlisten = ["tcp/127.0.0.1:{free_tcp_port()}"]\n'
        '[[actuators]]\nname = "x"\n[actuators.bus]\ninterface = "virtual"\n'
        f'channel = "deploy-{uuid.uuid4().hex[:8]}"\n',
        encoding="utf-8",
    )
    return path


def run_daemon_under_notify(
    tmp_path: Path, log_format: str, journal: str = "none"
) -> tuple[dict[str, str], dict[str, str], int | None, list[str]]:
    """Start the daemon with a fake $NOTIFY_SOCKET, stop it with SIGTERM once READY.

    ``journal``: "none" (no JOURNAL_STREAM), "stderr" (JOURNAL_STREAM names the stderr
    pipe, as systemd does), "inherited" (it names some other file). Returns the READY
    message, the STOPPING message, the exit code and the stderr lines.
    """
    env = {k: v for k, v in os.environ.items() if k != "JOURNAL_STREAM"}
    if journal == "inherited":
        info = os.stat("/dev/null")
        env["JOURNAL_STREAM"] = f"{info.st_dev}:{info.st_ino}"
    command = [sys.executable, "-m", "piezo_ilc.service.cli.main", "daemon", "--config",
               str(daemon_config(tmp_path, log_format))]
    with NotifiedProcess(command, tmp_path / "notify", cwd=REPO, env=env,
                         ready_timeout_s=START_TIMEOUT_S, journal=journal == "stderr") as run:
        stopping = run.stop()
    return run.ready, stopping, run.returncode, run.stderr.splitlines()


@pytest.mark.timeout(240)
def test_ready_then_stopping_and_logfmt_lines(tmp_path: Path) -> None:
    ready, stopping, code, lines = run_daemon_under_notify(tmp_path, "logfmt")
    assert ready["READY"] == "1" and ready["STATUS"] == "serving 1 actuator(s): x"
    assert stopping["STOPPING"] == "1"
    assert code == 0, lines
    records = [parse_logfmt(line) for line in lines]  # every line parses, or this raises
    assert records and all({"ts", "level", "logger", "msg"} <= set(r) for r in records)
    (ready_line,) = [r for r in records if r["msg"] == "daemon ready"]
    assert ready_line["level"] == "info" and ready_line["actuators"] == "x"
    assert ready_line["logger"] == "piezo_ilc.service.cli.daemon_cmd"
    assert ready_line["zenoh"].startswith("tcp/127.0.0.1:")


@pytest.mark.timeout(240)
def test_json_lines(tmp_path: Path) -> None:
    _, _, code, lines = run_daemon_under_notify(tmp_path, "json")
    assert code == 0, lines
    records = [json.loads(line) for line in lines]
    assert all({"ts", "level", "logger", "msg"} <= set(r) for r in records)
    (ready_line,) = [r for r in records if r["msg"] == "daemon ready"]
    assert ready_line["actuators"] == "x"


@pytest.mark.timeout(240)
def test_under_journald_lines_carry_the_priority_and_no_timestamp(tmp_path: Path) -> None:
    _, _, code, lines = run_daemon_under_notify(tmp_path, "logfmt", journal="stderr")
    assert code == 0, lines
    assert lines and all(line.startswith("<") for line in lines)
    info = [line for line in lines if "daemon ready" in line]
    assert len(info) == 1 and info[0].startswith("<6>level=info ")
    assert "ts" not in parse_logfmt(info[0][3:])


@pytest.mark.timeout(240)
def test_an_inherited_journal_variable_keeps_plain_lines(tmp_path: Path) -> None:
    _, _, code, lines = run_daemon_under_notify(tmp_path, "logfmt", journal="inherited")
    assert code == 0, lines
    assert lines and all(parse_logfmt(line)["ts"] for line in lines)


def test_sd_notify_without_systemd_sends_nothing() -> None:
    assert sd_notify("READY=1", environ={}) is False


def test_sd_notify_to_a_path_and_an_abstract_socket(tmp_path: Path) -> None:
    with FakeNotifySocket(tmp_path / "notify") as notify:
        assert sd_notify("READY=1\nSTATUS=up", environ={"NOTIFY_SOCKET": notify.address})
        assert notify.receive(5.0) == {"READY": "1", "STATUS": "up"}
    name = f"piezo-ilc-test-{uuid.uuid4().hex}"
    with FakeNotifySocket(abstract_name=name) as notify:
        assert notify.address == "@" + name
        assert sd_notify("STOPPING=1", environ={"NOTIFY_SOCKET": notify.address})
        assert notify.receive(5.0) == {"STOPPING": "1"}


def test_sd_notify_to_a_vanished_socket_is_logged_not_raised(
    tmp_path: Path, caplog: pytest.LogCaptureFixture
) -> None:
    with caplog.at_level(logging.WARNING):
        assert sd_notify("READY=1", environ={"NOTIFY_SOCKET": str(tmp_path / "gone")}) is False
    (record,) = caplog.records
    assert record.getMessage() == "cannot notify the service manager"
    assert record.notify_socket == str(tmp_path / "gone")  # type: ignore[attr-defined]
