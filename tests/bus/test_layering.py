"""Import boundaries: the protocol definition and the simulated board use no host-side code."""

from __future__ import annotations

import ast
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[2]


def _imported_modules(path: Path) -> set[str]:
    names: set[str] = set()
    for node in ast.walk(ast.parse(path.read_text(), filename=str(path))):
        if isinstance(node, ast.Import):
            names.update(alias.name for alias in node.names)
        elif isinstance(node, ast.ImportFrom) and node.module and node.level == 0:
            names.add(node.module)
    return names


@pytest.mark.parametrize("package", ["sim_bus", "drivers/protocol"])
def test_only_the_protocol_from_drivers(package: str) -> None:
    offenders = {
        f"{path.relative_to(ROOT)}: {name}"
        for path in sorted((ROOT / package).rglob("*.py"))
        for name in _imported_modules(path)
        if (name == "drivers" or name.startswith("drivers."))
        and not (name == "drivers.protocol" or name.startswith("drivers.protocol."))
    }
    assert not offenders
    # and never the service layer
    assert not {
        name
        for path in (ROOT / package).rglob("*.py")
        for name in _imported_modules(path)
        if name == "service" or name.startswith("service.")
    }
