"""`piezo-ilc` itself: a broken command module is a loud error, --version, complete help."""

from __future__ import annotations

import argparse
import importlib.metadata
from pathlib import Path

import pytest

from piezo_ilc.service.cli import main as cli
from piezo_ilc.service.cli.main import EXIT_BROKEN_INSTALL, BrokenCommandModule, build_parser


def _subcommand(name: str) -> argparse.ArgumentParser:
    parser = build_parser()
    (subparsers,) = [a for a in parser._actions if isinstance(a, argparse._SubParsersAction)]
    chosen: argparse.ArgumentParser = subparsers.choices[name]
    return chosen


def test_every_command_module_registers() -> None:
    parser = build_parser()
    (subparsers,) = [a for a in parser._actions if isinstance(a, argparse._SubParsersAction)]
    assert {"daemon", "sim", "tables", "learn", "status", "watch", "report", "demo"} <= set(
        subparsers.choices)


@pytest.mark.parametrize(
    ("source", "expected"),
    [
        (None, "No module named 'piezo_ilc_test_absent_cmd'"),
        ("import piezo_ilc_no_such_dependency\n",
         "ModuleNotFoundError: No module named 'piezo_ilc_no_such_dependency'"),
        ("raise RuntimeError('half-installed')\n", "RuntimeError: half-installed"),
        ("VALUE = 1\n", "has no register(subparsers)"),
    ],
    ids=["missing", "broken-dependency", "fails-on-import", "no-register"],
)
def test_a_broken_command_module_is_a_loud_error(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch, capsys: pytest.CaptureFixture[str],
    source: str | None, expected: str,
) -> None:
    name = "piezo_ilc_test_absent_cmd"
    if source is not None:
        (tmp_path / f"{name}.py").write_text(source, encoding="utf-8")
        monkeypatch.syspath_prepend(str(tmp_path))
    modules = (*cli.COMMAND_MODULES, name)
    with pytest.raises(BrokenCommandModule, match=name):
        build_parser(modules)
    monkeypatch.setattr(cli, "COMMAND_MODULES", modules)
    monkeypatch.setattr(cli, "build_parser", lambda: build_parser(modules))
    # Every command refuses, not only the broken one: the installation is not what was built.
    assert cli.main(["daemon", "--config", "x.toml", "--check"]) == EXIT_BROKEN_INSTALL
    err = capsys.readouterr().err
    assert err.startswith(f"piezo-ilc: broken installation: command module {name} ")
    assert expected in err and "Traceback" not in err


def test_version(capsys: pytest.CaptureFixture[str]) -> None:
    with pytest.raises(SystemExit) as exited:
        cli.main(["--version"])
    assert exited.value.code == 0
    assert capsys.readouterr().out == f"piezo-ilc {importlib.metadata.version('piezo-ilc')}\n"


@pytest.mark.parametrize("command", ["daemon", "sim"])
def test_help_is_complete_with_plain_metavars(command: str) -> None:
    parser = _subcommand(command)
    assert parser.description
    for action in parser._actions:
        assert action.help and action.help != argparse.SUPPRESS, action.dest
        if action.option_strings and action.nargs != 0:
            # An explicit metavar says what to type; argparse's default is the internal
            # destination name (SET_STEP_SIZE, ...).
            assert action.metavar is not None, action.dest


@pytest.mark.parametrize(
    ("argv", "expected"),
    [
        (["sim", "--interface", "virtual", "--channel", "c", "--node-id", "16"],
         "piezo-ilc sim: --node-id 16 is outside the protocol's node range 0..15"),
        (["sim", "--interface", "virtual", "--channel", "c", "--actuator", "/no/such.toml"],
         "piezo-ilc sim: actuator '/no/such.toml': no actuator named"),
        (["sim", "--interface", "virtual", "--channel", "c", "--watchdog-ms", "0"],
         "piezo-ilc sim: --watchdog-ms must be > 0"),
    ],
)
def test_sim_refuses_bad_arguments_in_plain_words(
    capsys: pytest.CaptureFixture[str], argv: list[str], expected: str
) -> None:
    assert cli.main(argv) == 2
    err = capsys.readouterr().err
    assert err.startswith(expected) and "Traceback" not in err


def test_sim_runs_and_logs_structured_lines(capsys: pytest.CaptureFixture[str]) -> None:
    argv = ["sim", "--interface", "virtual", "--channel", "deploy-sim", "--actuator", "ideal",
            "--duration", "0.2", "--log-level", "INFO", "--log-format", "json"]
    assert cli.main(argv) == 0
    captured = capsys.readouterr()
    assert captured.out.startswith("sim board ready: node 1 on virtual:deploy-sim")
    assert '"msg": "sim board ready", "node_id": 1, "bus": "virtual:deploy-sim"' in captured.err
