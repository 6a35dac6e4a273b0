"""Every documented exit code, checked: one row per code and cause.

Sources: docs/operator.md "Exit codes" (operator commands: 0 accepted, 1 refused, 2 bad
command line or settings, 3 no daemon / actuator not announced / no reply, 4 malformed
reply, 5 stale schemas, 6 more than one node answered), docs/deploy.md "The unit" and
README (daemon: 0 clean stop or valid --check, 2 bad configuration, 3 cannot start), the
`sim` help (2 bad arguments, 3 bus unusable). The operator rows run the real command as a
subprocess against one `piezo-ilc lab` for the module; 4 and 6 need a misbehaving Zenoh
peer, so their rows check the mapping of those errors to codes in-process.
"""

from __future__ import annotations

import subprocess
import sys
from collections.abc import Iterator
from pathlib import Path

import pytest

from piezo_ilc.service.cli.lab_cmd import READY_LINE
from piezo_ilc.service.cli.main import main
from piezo_ilc.service.cli.operator_cmd import (
    EXIT_CONFLICT,
    EXIT_MALFORMED,
    MAX_HISTORY_LIMIT,
    exit_for,
)
from piezo_ilc.service.zenoh_api.errors import ConflictingReplies, MalformedReply
from piezo_ilc.service.zenoh_api.server import MAX_HISTORY_LIMIT as DAEMON_HISTORY_LIMIT
from tests.conftest import free_tcp_port
from tests.operator.rig import REPO
from tests.operator.test_lab_cmd import READY_TIMEOUT_S, Process

CLI_TIMEOUT_S = 60.0  # one command on two shared cores


def cli(*argv: str) -> subprocess.CompletedProcess[str]:
    return subprocess.run(
        [sys.executable, "-m", "piezo_ilc.service.cli.main", *argv], cwd=REPO,
        capture_output=True, text=True, timeout=CLI_TIMEOUT_S, check=False,
    )


@pytest.fixture(scope="module")
def lab_endpoint(tmp_path_factory: pytest.TempPathFactory) -> Iterator[str]:
    endpoint = f"tcp/127.0.0.1:{free_tcp_port()}"
    ledger = tmp_path_factory.mktemp("lab") / "ledger.sqlite3"
    lab = Process(["lab", "--listen", endpoint, "--bus-port", "0", "--ledger", str(ledger)])
    try:
        lab.wait_for_line(READY_LINE, READY_TIMEOUT_S)
        yield endpoint
    finally:
        lab.stop()


OPERATOR_ROWS = [
    # (exit code, why, command line without --connect)
    (0, "accepted", ["status", "x"]),
    (0, "accepted, a negative target without '='", ["move", "x", "--to", "-1e-6"]),
    (1, "refused: beyond the soft limit", ["move", "x", "--to", "1"]),
    (1, "refused: a gain out of range", ["set", "x", "--gain", "-1"]),
    (2, "bad command line: --limit out of range", ["history", "x", "--limit", "0"]),
    (2, "bad command line: --to missing", ["move", "x"]),
    (2, "bad command line: set without a change", ["set", "x"]),
    (2, "bad settings: a missing --zenoh-config", ["status", "x", "--zenoh-config",
                                                   "/nonexistent/zenoh.json5"]),
    (3, "actuator not announced", ["start", "nope"]),
]


@pytest.mark.parametrize(
    ("code", "why", "argv"), OPERATOR_ROWS, ids=[row[1] for row in OPERATOR_ROWS]
)
def test_operator_exit_codes(lab_endpoint: str, code: int, why: str, argv: list[str]) -> None:
    result = cli(*argv, "--connect", lab_endpoint)
    assert result.returncode == code, (why, result.stdout, result.stderr)
    if code != 0:
        assert result.stderr.strip(), why  # a reason, always
        assert "Traceback" not in result.stderr


def test_no_daemon_is_exit_3() -> None:
    port = free_tcp_port()  # nothing listens there
    result = cli("status", "--connect", f"tcp/127.0.0.1:{port}")
    assert result.returncode == 3, result.stderr


def test_stale_schemas_are_exit_5(tmp_path: Path) -> None:
    result = cli("schemas", "--check", "--out", str(tmp_path))
    assert result.returncode == 5, result.stderr
    assert cli("schemas", "--out", str(tmp_path)).returncode == 0
    assert cli("schemas", "--check", "--out", str(tmp_path)).returncode == 0


@pytest.mark.parametrize(
    ("error", "code"),
    [
        (MalformedReply("piezo/x/status: not a valid StatusPayload"), EXIT_MALFORMED),
        (ConflictingReplies("piezo/x/status", ["a1", "b2"]), EXIT_CONFLICT),
    ],
)
def test_malformed_and_conflicting_replies_map_to_4_and_6(
    error: Exception, code: int, capsys: pytest.CaptureFixture[str]
) -> None:
    assert (EXIT_MALFORMED, EXIT_CONFLICT) == (4, 6)  # as docs/operator.md numbers them
    assert exit_for(error) == code
    assert capsys.readouterr().err.startswith("piezo-ilc: ")


def test_the_cli_history_bound_is_the_daemons() -> None:
    assert MAX_HISTORY_LIMIT == DAEMON_HISTORY_LIMIT


def _daemon_toml(tmp_path: Path, extra: str = "", channel: str = "") -> Path:
    path = tmp_path / "daemon.toml"
    path.write_text(f"""
zenoh_enabled = false
{extra}
[ledger]
path = "{tmp_path / 'ledger.sqlite3'}"
[[actuators]]
name = "x"
[actuators.bus]
interface = "remote"
channel = "{channel or 'ws://127.0.0.1:1/'}"
""")
    return path


def exit_code_of(argv: list[str]) -> int:
    """``main(argv)`` in this process, argparse's SystemExit included (the same code as the
    entry point, without the interpreter's start-up)."""
    try:
        return main(argv)
    except SystemExit as exc:
        return int(exc.code or 0)


def test_daemon_check_of_a_valid_configuration_is_exit_0(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    assert exit_code_of(["daemon", "--check", "--config", str(_daemon_toml(tmp_path))]) == 0
    assert capsys.readouterr().out.startswith("configuration valid")


def test_daemon_with_a_bad_configuration_is_exit_2(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    config = _daemon_toml(tmp_path, extra="colour = 1")
    assert exit_code_of(["daemon", "--config", str(config)]) == 2
    assert "colour: unknown key" in capsys.readouterr().err


def test_daemon_that_cannot_reach_its_bus_is_exit_3(tmp_path: Path) -> None:
    channel = f"ws://127.0.0.1:{free_tcp_port()}/"  # nothing serves a bus there
    result = cli("daemon", "--config", str(_daemon_toml(tmp_path, channel=channel)))
    assert result.returncode == 3, result.stderr


@pytest.mark.parametrize(
    ("argv", "code"),
    [
        (["sim", "--serve-bus", "0", "--node-id", "99"], 2),
        (["sim", "--node-id", "1"], 2),  # no bus at all
        (["sim", "--interface", "remote", "--channel", f"ws://127.0.0.1:{free_tcp_port()}/"], 3),
        (["lab", "--boards", "0"], 2),
        (["history", "x", "--limit", "10001"], 2),
    ],
)
def test_other_commands_exit_codes(
    argv: list[str], code: int, capsys: pytest.CaptureFixture[str]
) -> None:
    assert exit_code_of(argv) == code
    assert capsys.readouterr().err.strip()  # with a reason
