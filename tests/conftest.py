"""Shared test fixtures: free loopback ports, lingering-task detection, vcan detection."""

from __future__ import annotations

import asyncio
import inspect
import os
import socket
from collections.abc import AsyncIterator

import pytest
import pytest_asyncio


def vcan_available(channel: str = "vcan0") -> bool:
    """True when a SocketCAN interface named ``channel`` exists on this machine."""
    return os.path.exists(f"/sys/class/net/{channel}")


def pytest_collection_modifyitems(config: pytest.Config, items: list[pytest.Item]) -> None:
    # vcan tests run wherever vcan0 exists; elsewhere they are reported as skipped with
    # the reason (CI runs them inside the VM of ../shared/vcan-vm.md as a separate step).
    for item in items:
        function = getattr(item, "function", None)
        if function is not None and inspect.iscoroutinefunction(function):
            item.add_marker(pytest.mark.usefixtures("no_lingering_tasks"))
    if vcan_available():
        return
    skip = pytest.mark.skip(
        reason="no SocketCAN vcan0 on this machine (run: ../shared/tools/vcan-vm.sh "
        ".venv/bin/python -m pytest -m vcan tests/ , or create vcan0 as in deploy/)"
    )
    for item in items:
        if "vcan" in item.keywords:
            item.add_marker(skip)


def free_tcp_port() -> int:
    """A TCP port on 127.0.0.1 that was free a moment ago."""
    with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as sock:
        sock.bind(("127.0.0.1", 0))
        port: int = sock.getsockname()[1]
        return port


@pytest.fixture
def free_port() -> int:
    return free_tcp_port()


@pytest_asyncio.fixture
async def no_lingering_tasks() -> AsyncIterator[None]:
    """Fail an async test that leaves tasks running on its event loop (added to every
    coroutine test by ``pytest_collection_modifyitems``)."""
    yield
    await asyncio.sleep(0)  # let tasks that were cancelled at teardown finish
    current = asyncio.current_task()
    pending = [t for t in asyncio.all_tasks() if t is not current and not t.done()]
    for task in pending:
        task.cancel()
    assert not pending, f"lingering tasks: {pending}"
