"""What the operator commands print: no terminal escapes, 80 columns, plain errors, help."""

from __future__ import annotations

import argparse
import time
from pathlib import Path

import pytest

from piezo_ilc.service.api.models import AxisState, StatusPayload
from piezo_ilc.service.cli.main import build_parser
from piezo_ilc.service.cli.operator_cmd import status_lines
from piezo_ilc.service.zenoh_api.server import OperatorSurface
from piezo_ilc.service.zenoh_api.settings import ZenohSettings
from piezo_ilc.service.zenoh_api.untrusted import printable
from tests.conftest import free_tcp_port
from tests.operator.fake_axis import FakeAxis
from tests.operator.rig import run_cli

HOSTILE = "stuck \x1b[2J\x1b]0;owned\x07 \x9b31m \u202egnp.exe \r\nfake line"


class HostileAxis(FakeAxis):
    """An axis whose reason and faults carry terminal escapes (as an impostor's would)."""

    def status(self) -> StatusPayload:
        return StatusPayload(
            actuator=self.name,
            state=AxisState.FAULT,
            reason=HOSTILE,
            faults=[HOSTILE, "a long fault text " * 8],
            time_unix_s=time.time(),
        )


def test_printable_escapes_every_control_and_keeps_the_text() -> None:
    shown = printable(HOSTILE)
    assert shown.isprintable()
    assert "\\x1b[2J" in shown and "\\x9b" in shown and "\\u202e" in shown and "\\x0d\\x0a" in shown
    assert printable("α ≤ 21 Hz, ok") == "α ≤ 21 Hz, ok"


def test_status_lines_fit_80_columns() -> None:
    status = HostileAxis("actuator-with-a-long-name").status()
    lines = status_lines(status)
    assert len(lines) >= 3 and all(len(line) <= 80 for line in lines), lines
    assert all(line.isprintable() for line in lines)


async def test_status_command_prints_no_escape_from_the_network() -> None:
    port = free_tcp_port()
    surface = OperatorSurface(
        {"x": HostileAxis("x")}, ZenohSettings(listen=[f"tcp/127.0.0.1:{port}"])
    )
    await surface.start()
    try:
        text = await run_cli("status", "--connect", f"tcp/127.0.0.1:{port}")
        as_json = await run_cli("status", "x", "--json", "--connect", f"tcp/127.0.0.1:{port}")
    finally:
        await surface.close()
    assert text.returncode == 0, text.stderr
    for output in (text.stdout, as_json.stdout):
        assert "\x1b" not in output and "\x9b" not in output and "\u202e" not in output
        assert "\r" not in output
    assert "\\x1b[2J" in text.stdout and "x: fault" in text.stdout
    assert all(len(line) <= 80 for line in text.stdout.splitlines())
    assert "\\u001b[2J" in as_json.stdout  # the JSON keeps the text, escaped


async def test_errors_are_plain_words(tmp_path: Path) -> None:
    bad = tmp_path / "bad.json5"
    bad.write_text("{ mode: 'peer', bogus: 1 }")
    refused = await run_cli("status", "--zenoh-config", str(bad))
    assert refused.returncode == 2, refused.stderr
    assert "unknown field 'bogus'" in refused.stderr and "line 1" in refused.stderr
    nobody = await run_cli("status", "--connect", f"tcp/127.0.0.1:{free_tcp_port()}")
    assert nobody.returncode == 3
    bad_endpoint = await run_cli("status", "--connect", "127.0.0.1:7447")
    assert bad_endpoint.returncode == 2 and "expected <protocol>/<address>" in bad_endpoint.stderr
    for result in (refused, nobody, bad_endpoint):
        assert len(result.stderr.strip().splitlines()) == 1, result.stderr  # one line
        for internal in (".rs:", "Single(", "Message {", "pydantic", "Traceback", "type="):
            assert internal not in result.stderr, (internal, result.stderr)


def _subparsers(parser: argparse.ArgumentParser) -> dict[str, argparse.ArgumentParser]:
    for action in parser._actions:
        if isinstance(action, argparse._SubParsersAction):
            return dict(action.choices)
    raise AssertionError("no sub-commands")


OWNED = (
    "start",
    "stop",
    "pause",
    "resume",
    "abort",
    "estop",
    "set",
    "status",
    "history",
    "schemas",
    "watch",
    "report",
    "demo",
    "export-trial",
)


@pytest.mark.parametrize("name", OWNED)
def test_every_option_has_help_and_a_plain_metavar(name: str) -> None:
    parser = _subparsers(build_parser())[name]
    assert parser.description or name in ("watch", "report", "demo"), name
    for action in parser._actions:
        if isinstance(action, argparse._HelpAction):
            continue
        assert action.help, (name, action.dest)
        shown = action.metavar or (action.dest.upper() if action.option_strings else action.dest)
        if action.nargs != 0:
            assert "_" not in str(shown) or str(shown) in ("DAEMON_TOML", "FILE_JSON5"), (
                name,
                shown,
            )
    parser.format_help()  # renders
