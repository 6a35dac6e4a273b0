"""CLI start-up: `--version`, `status` and `estop` import no heavy module.

A fact that can fail, not a time: each command runs as ``python -X importtime`` and the
modules it imported are read from that report. `status` and `estop` run their handler for
real, against a loopback port where nothing listens (exit 3, no daemon), so the imports of
the error path count too. The wall times are printed by benchmarks/bench_cli_startup.py.
"""

from __future__ import annotations

import subprocess
import sys

import pytest

from tests.conftest import free_tcp_port
from tests.operator.rig import REPO

# Modules an operator's command must never wait for: scipy and numpy (~2 s under load),
# matplotlib, the learning core, the simulated board.
FORBIDDEN_PREFIXES = (
    "scipy",
    "numpy",
    "matplotlib",
    "piezo_ilc.service.learning",
    "piezo_ilc.sim_bus",
)
COMMAND_TIMEOUT_S = 60.0  # a child on two shared cores; the command itself takes < 5 s


def imported_modules(importtime_report: str) -> set[str]:
    """Module names in a ``-X importtime`` report on stderr."""
    names = set()
    for line in importtime_report.splitlines():
        if line.startswith("import time:") and line.count("|") == 2:
            name = line.rsplit("|", 1)[1].strip()
            if name != "package":  # the header row
                names.add(name)
    return names


def forbidden(names: set[str]) -> list[str]:
    return sorted(
        n for n in names if any(n == p or n.startswith(p + ".") for p in FORBIDDEN_PREFIXES)
    )


def run_with_importtime(*argv: str) -> tuple[int, set[str]]:
    completed = subprocess.run(
        [sys.executable, "-X", "importtime", "-m", "piezo_ilc.service.cli.main", *argv],
        cwd=REPO, capture_output=True, text=True, timeout=COMMAND_TIMEOUT_S, check=False,
    )
    return completed.returncode, imported_modules(completed.stderr)


def test_the_report_parser_sees_a_heavy_import() -> None:
    """The check itself can fail: a command that does import numpy is caught."""
    completed = subprocess.run(
        [sys.executable, "-X", "importtime", "-c", "import numpy"],
        capture_output=True, text=True, timeout=COMMAND_TIMEOUT_S, check=True,
    )
    assert "numpy" in forbidden(imported_modules(completed.stderr))


def test_version_imports_nothing_heavy() -> None:
    code, names = run_with_importtime("--version")
    assert code == 0
    assert "argparse" in names  # the report was read
    assert forbidden(names) == []


@pytest.mark.parametrize("command", ["status", "estop"])
def test_operator_commands_import_nothing_heavy(command: str) -> None:
    port = free_tcp_port()  # nothing listens there: the command fails fast with exit 3
    code, names = run_with_importtime(
        command, "x", "--connect", f"tcp/127.0.0.1:{port}", "--timeout", "0.5"
    )
    assert code == 3
    assert "zenoh" in names  # the handler did run: it opened a session
    assert forbidden(names) == []
