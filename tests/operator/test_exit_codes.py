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
    # (exit code, why, command line without --connect, text the operator must see or None).
    # Run in this order against one lab; the refusals' texts are the error wording of
    # docs/operator.md: one sentence naming the field, the value and what is allowed.
    (0, "accepted", ["status", "x"], "x: idle"),
    (0, "accepted, a negative target without '='", ["move", "x", "--to", "-1e-6"],
     "x: move accepted"),
    (1, "refused: beyond the soft limit", ["move", "x", "--to", "1"],
     "x: move refused: target 1 m is beyond the soft limit"),
    (1, "refused: a target that is no number", ["move", "x", "--to", "nan"],
     "x: move refused: position_m nan is not a finite number"),
    (1, "refused: a frequency bound out of range",
     ["move", "x", "--to", "1e-6", "--max-frequency", "-5"],
     "x: move refused: max_step_frequency_hz -5 is outside [1, 100]"),
    (1, "refused: a gain out of range", ["set", "x", "--gain", "-1"],
     "x: set refused: learning_gain -1 is not > 0"),
    (1, "refused: a gain beyond convergence", ["set", "x", "--gain", "1e20"],
     "x: set refused: learning gain γ = 1e+20 V/m gives"),
    (1, "refused: cycles out of range", ["set", "x", "--cycles", "0"],
     "x: set refused: cycles_per_trial 0 is outside [1, 10000]"),
    (1, "refused: a frequency out of range", ["set", "x", "--frequencies", "1,500"],
     "x: set refused: step_frequencies_hz[1] 500 is outside [-100, 100]"),
    (1, "refused: a jog too fast", ["jog", "x", "--velocity", "1"],
     "x: jog refused: jog at 1 m/s needs f_alpha"),
    (1, "refused: a velocity that is no number", ["jog", "x", "--velocity", "inf"],
     "x: jog refused: velocity_m_per_s inf is not a finite number"),
    (2, "bad command line: --limit out of range", ["history", "x", "--limit", "0"],
     "argument --limit: 0 is outside [1, 10000]"),
    (2, "bad command line: --to missing", ["move", "x"], "required: --to"),
    (2, "bad command line: set without a change", ["set", "x"], "set needs"),
    (2, "bad settings: a missing --zenoh-config",
     ["status", "x", "--zenoh-config", "/nonexistent/zenoh.json5"], None),
    (3, "actuator not announced", ["start", "nope"], "no daemon announces actuator 'nope'"),
    (0, "accepted, a negative velocity without '='", ["jog", "x", "--velocity", "-20e-6"],
     "x: jog accepted"),
    (0, "accepted: hold", ["hold", "x"], "x: hold accepted"),
]
INTERNALS = ("Traceback", "pydantic", "validation error", "type=", "input_value")


@pytest.mark.parametrize(
    ("code", "why", "argv", "text"), OPERATOR_ROWS, ids=[row[1] for row in OPERATOR_ROWS]
)
def test_operator_exit_codes_and_texts(
    lab_endpoint: str, code: int, why: str, argv: list[str], text: str | None
) -> None:
    result = cli(*argv, "--connect", lab_endpoint)
    assert result.returncode == code, (why, result.stdout, result.stderr)
    shown = result.stdout if code == 0 else result.stderr
    if text is not None:
        assert text in shown, (why, shown)
    if code != 0:
        assert result.stderr.strip(), why  # a reason, always
        assert not any(word in result.stderr for word in INTERNALS), result.stderr
    if code == 1:  # one line, the command's prefix once
        assert len(result.stderr.strip().splitlines()) == 1, result.stderr
        assert result.stderr.count(f"{argv[0]} refused") == 1, result.stderr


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
