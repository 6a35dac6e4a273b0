"""Several lab PCs on loopback: two daemons in two processes, joined through a Zenoh router.

Each daemon process has its own simulated board on its own virtual bus and its own
ledger. A third process (the CLI) talks only to the router and reaches both actuators:
status, watch, commands. The router enforces deploy/zenoh/router.json5: the daemons log
in as "piezo-ilc" with deploy/zenoh/daemon-client.json5, the CLI as operator or viewer.
The daemons are clients of the router and listen nowhere (with gossip off, a router does
not forward between peers: docs/operator.md, "Several lab PCs").
"""

from __future__ import annotations

import asyncio
import json
import sys
import uuid
from collections.abc import AsyncIterator
from contextlib import AsyncExitStack, asynccontextmanager
from pathlib import Path

import pytest

from tests.conftest import free_tcp_port
from tests.operator.rig import REPO, run_cli
from tests.operator.secure_rig import DEPLOY_ZENOH, client_config, credentials

HERE = Path(__file__).parent
READY_TIMEOUT_S = 60.0  # a process imports numpy, zenoh and the daemon on two shared cores


async def _ready(proc: asyncio.subprocess.Process, what: str) -> object:
    assert proc.stdout is not None
    line = await asyncio.wait_for(proc.stdout.readline(), READY_TIMEOUT_S)
    if not line:
        stderr = await proc.stderr.read() if proc.stderr is not None else b""
        raise AssertionError(f"{what} ended before it was ready: {stderr.decode()[-2000:]}")
    return json.loads(line)["ready"]


@asynccontextmanager
async def process(*argv: str, what: str) -> AsyncIterator[asyncio.subprocess.Process]:
    proc = await asyncio.create_subprocess_exec(
        sys.executable,
        *argv,
        cwd=REPO,
        stdin=asyncio.subprocess.PIPE,
        stdout=asyncio.subprocess.PIPE,
        stderr=asyncio.subprocess.PIPE,
    )
    try:
        await _ready(proc, what)
        yield proc
    finally:
        if proc.returncode is None:
            proc.terminate()
            try:
                await asyncio.wait_for(proc.wait(), 30)
            except TimeoutError:
                proc.kill()
                await proc.wait()


def daemon_toml(tmp_path: Path, name: str, router: str) -> Path:
    zenoh = (
        f'mode = "client"\nlisten = []\nconfig_file = "{DEPLOY_ZENOH / "daemon-client.json5"}"\n'
    )
    path = tmp_path / f"daemon-{name}.toml"
    path.write_text(
        "status_period_s = 0.25\n"
        'log_level = "WARNING"\n'
        'learning_worker = "thread"\n'
        f'[ledger]\npath = "{tmp_path / f"ledger-{name}.sqlite3"}"\n'
        f'[zenoh]\n{zenoh}connect = ["{router}"]\n'
        f'[[actuators]]\nname = "{name}"\nnode_id = 1\nfd = true\n'
        f'bus = {{ interface = "virtual", channel = "lab-{name}-{uuid.uuid4().hex[:8]}", '
        "fd = true }\n"
        "campaign = { trials = 40, step_frequencies_hz = [10.0], cycles_per_trial = 3, "
        "settle_s = 0.05 }\n"
    )
    return path


@pytest.mark.timeout(240)
async def test_two_lab_pcs_through_a_router(tmp_path: Path) -> None:
    router = f"tcp/127.0.0.1:{free_tcp_port()}"
    router_args = [
        str(HERE / "router_proc.py"),
        router,
        str(DEPLOY_ZENOH / "router.json5"),
        str(credentials(tmp_path)),
    ]
    operator = ["--connect", router, "--zenoh-config", str(client_config(tmp_path, "operator"))]
    viewer = ["--connect", router, "--zenoh-config", str(client_config(tmp_path, "viewer"))]
    async with AsyncExitStack() as stack:
        await stack.enter_async_context(process(*router_args, what="router"))
        for seed, name in enumerate(("a", "b")):
            toml = daemon_toml(tmp_path, name, router)
            await stack.enter_async_context(
                process(
                    str(HERE / "lab_daemon_proc.py"), str(toml), str(seed), what=f"daemon {name}"
                )
            )
        status = await run_cli("status", *viewer)
        assert status.returncode == 0, status.stderr
        assert [line.split(":")[0] for line in status.stdout.splitlines() if ": " in line] == [
            "a",
            "b",
        ]
        started = await run_cli("start", "b", *operator)
        assert started.returncode == 0, started.stderr
        assert "b: start accepted" in started.stdout
        watched = await run_cli("watch", "--duration", "4", *viewer)
        assert watched.returncode == 0, watched.stderr
        rows = {
            line.split()[0]
            for line in watched.stdout.splitlines()
            if line.split()[:1] in (["a"], ["b"])
        }
        assert rows == {"a", "b"}, watched.stdout
        one = await run_cli("status", "b", "--json", *viewer)
        assert one.returncode == 0, one.stderr
        assert json.loads(one.stdout)["state"] in ("connecting", "uploading", "running", "learning")
        stopped = await run_cli("stop", "b", *operator)
        assert stopped.returncode == 0, stopped.stderr
        refused = await run_cli("start", "a", "--timeout", "2", *viewer)
        assert refused.returncode == 3 and "no reply" in refused.stderr, refused.stderr
        nobody = await run_cli("status", "--connect", router)  # no credentials
        assert nobody.returncode == 3
