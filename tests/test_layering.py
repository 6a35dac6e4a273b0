"""Import boundaries, read from the source: dependencies point one way, the learning core
and the simulator's plant are pure, the simulated board uses only the protocol.

``service`` → ``drivers`` → python-can; ``sim_bus`` uses ``drivers.protocol`` and nothing
else of the project's host side; ``service.learning`` imports no I/O, no asyncio.
"""

from __future__ import annotations

import ast
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
NAMESPACE = "piezo_ilc"

# What a pure numpy module may not import (I/O, concurrency, networking, the bus).
IMPURE = ("asyncio", "socket", "sqlite3", "zenoh", "can", "isotp", "threading",
          "multiprocessing", "subprocess", "concurrent", "selectors", "logging")


def imported_modules(path: Path) -> set[str]:
    """Absolute module names imported by one file (relative imports are not used here)."""
    names: set[str] = set()
    for node in ast.walk(ast.parse(path.read_text(), filename=str(path))):
        if isinstance(node, ast.Import):
            names.update(alias.name for alias in node.names)
        elif isinstance(node, ast.ImportFrom) and node.module:
            assert node.level == 0, f"{path}: relative import of {node.module}"
            names.add(node.module)
    return names


def within(name: str, package: str) -> bool:
    return name == package or name.startswith(package + ".")


def offenders(folder: str, forbidden: tuple[str, ...], allowed: tuple[str, ...] = ()) -> set[str]:
    found = set()
    for path in sorted((ROOT / folder).rglob("*.py")):
        for name in imported_modules(path):
            if any(within(name, f) for f in forbidden) and not any(
                within(name, a) for a in allowed
            ):
                found.add(f"{path.relative_to(ROOT)}: {name}")
    return found


def test_the_project_imports_itself_through_one_namespace() -> None:
    bare = set()
    for folder in ("service", "drivers", "sim_bus", "tests", "benchmarks", "scripts"):
        bare |= offenders(folder, ("service", "drivers", "sim_bus"))
    assert not bare, "import the project as piezo_ilc.<package>"


def test_drivers_never_import_the_service_or_the_simulator() -> None:
    assert not offenders("drivers", (f"{NAMESPACE}.service", f"{NAMESPACE}.sim_bus"))


def test_the_protocol_definition_has_no_host_side() -> None:
    assert not offenders(
        "drivers/protocol", (f"{NAMESPACE}.drivers",), (f"{NAMESPACE}.drivers.protocol",)
    )


def test_the_simulator_uses_only_the_protocol() -> None:
    assert not offenders(
        "sim_bus",
        (f"{NAMESPACE}.service", f"{NAMESPACE}.drivers"),
        (f"{NAMESPACE}.drivers.protocol",),
    )


@pytest.mark.parametrize("folder", ["service/learning", "sim_bus/plant"])
def test_pure_numpy_cores(folder: str) -> None:
    assert not offenders(folder, IMPURE), "the learning core and the plant are pure numpy"


def test_the_learning_core_needs_nothing_of_the_daemon() -> None:
    assert not offenders(
        "service/learning",
        (f"{NAMESPACE}.service", f"{NAMESPACE}.drivers", f"{NAMESPACE}.sim_bus"),
        (f"{NAMESPACE}.service.learning", f"{NAMESPACE}.drivers.protocol"),
    )
