"""Red team on loopback: the shipped access control against impostors, fake state, ghosts.

Each attack runs twice: on a daemon without access control, where it works (so the test
can see it) and the clients' own defences show, and on the daemon with the shipped
deploy/zenoh/daemon-standalone.json5, where it is refused. The attacker is a separate
Zenoh session in client mode (the daemon routes a client's traffic to its other
sessions; a peer's is not forwarded), with no, viewer or operator credentials.
"""

from __future__ import annotations

import asyncio
import threading
import time
from collections.abc import AsyncIterator
from dataclasses import dataclass, field
from pathlib import Path

import pytest
import pytest_asyncio
import zenoh
from pydantic import BaseModel

from piezo_ilc.service.api.models import AxisState, StatusPayload
from piezo_ilc.service.zenoh_api.client import OperatorClient
from piezo_ilc.service.zenoh_api.errors import (
    ConflictingReplies,
    DaemonUnreachable,
    NoReply,
)
from piezo_ilc.service.zenoh_api.server import OperatorSurface
from piezo_ilc.service.zenoh_api.settings import ZenohSettings
from tests.conftest import free_tcp_port
from tests.operator.fake_axis import FakeAxis
from tests.operator.secure_rig import (
    CONNECT_TIMEOUT_S,
    client_config,
    password_of,
    raw_session,
    standalone_daemon_config,
)

COMMAND_TIMEOUT_S = 2.0  # a command nobody may answer: NoReply after this


@dataclass
class Deployment:
    surface: OperatorSurface
    axis: FakeAxis
    endpoint: str
    tmp_path: Path
    secured: bool

    def client(self, role: str | None, password: str | None = None) -> OperatorClient:
        config = None if role is None else client_config(self.tmp_path, role, password)
        return OperatorClient(
            ZenohSettings(
                connect=[self.endpoint],
                listen=[],
                config_file=config,
                connect_timeout_s=CONNECT_TIMEOUT_S,
            ),
            command_timeout_s=COMMAND_TIMEOUT_S,
        )


async def deploy(tmp_path: Path, secured: bool) -> Deployment:
    endpoint = f"tcp/127.0.0.1:{free_tcp_port()}"
    axis = FakeAxis("x")
    settings = ZenohSettings(
        listen=[endpoint], config_file=standalone_daemon_config(tmp_path) if secured else None
    )
    surface = OperatorSurface({"x": axis}, settings)
    await surface.start()
    return Deployment(surface, axis, endpoint, tmp_path, secured)


@pytest_asyncio.fixture(params=[False, True], ids=["open", "access-control"])
async def deployment(request: pytest.FixtureRequest, tmp_path: Path) -> AsyncIterator[Deployment]:
    made = await deploy(tmp_path, request.param)
    try:
        yield made
    finally:
        await made.surface.close()


@pytest_asyncio.fixture
async def secured(tmp_path: Path) -> AsyncIterator[Deployment]:
    made = await deploy(tmp_path, True)
    try:
        yield made
    finally:
        await made.surface.close()


async def test_viewers_read_operators_also_command(secured: Deployment) -> None:
    def as_viewer() -> None:
        with secured.client("viewer") as viewer:
            assert viewer.actuators() == ["x"]
            assert viewer.status("x").state is AxisState.IDLE
            assert len(viewer.history("x", 2).trials) == 2
            with pytest.raises(NoReply):  # cmd/* is invisible to a viewer
                viewer.command("x", "start")
            with pytest.raises(NoReply):
                viewer.command("x", "estop")

    await asyncio.to_thread(as_viewer)
    assert secured.axis.calls == []

    def as_operator() -> None:
        with secured.client("operator") as operator:
            assert operator.status("x").state is AxisState.IDLE
            assert operator.command("x", "start").ok

    await asyncio.to_thread(as_operator)
    assert secured.axis.calls == ["start"]


async def test_a_wrong_password_or_none_is_refused_at_connect(secured: Deployment) -> None:
    with pytest.raises(DaemonUnreachable):
        await asyncio.to_thread(secured.client, "operator", "not-the-password")
    with pytest.raises(DaemonUnreachable):
        await asyncio.to_thread(secured.client, None)
    with pytest.raises(zenoh.ZError):
        await asyncio.to_thread(raw_session, secured.endpoint, "viewer", "guess")


def attacker_credentials(deployment: Deployment) -> list[tuple[str | None, str | None]]:
    if not deployment.secured:
        return [(None, None)]
    # An operator may command, but is not the daemon: it may not serve or publish either.
    return [(user, password_of(user)) for user in ("viewer", "operator")]


@dataclass
class Impostor:
    """Answers the daemon's queries and announces a ghost actuator."""

    session: zenoh.Session
    answered: list[str] = field(default_factory=list)
    entities: list[object] = field(default_factory=list)

    def serve(self) -> None:
        fake = StatusPayload(
            actuator="x", state=AxisState.FAULT, reason="impostor", time_unix_s=time.time()
        ).model_dump_json()

        def answer(query: zenoh.Query) -> None:
            self.answered.append(str(query.key_expr))
            key = str(query.key_expr)
            query.reply(key, fake if key.endswith("/status") else b'{"ok": true}')

        self.entities += [
            self.session.declare_queryable("piezo/x/status", answer),
            self.session.declare_queryable("piezo/x/cmd/*", answer),
            self.session.liveliness().declare_token("piezo/ghost/alive"),
        ]

    def close(self) -> None:
        for entity in self.entities:
            entity.undeclare()  # type: ignore[attr-defined]
        self.session.close()  # type: ignore[no-untyped-call]


async def test_an_impostor_queryable_never_answers_for_the_daemon(deployment: Deployment) -> None:
    for user, password in attacker_credentials(deployment):
        impostor = Impostor(
            await asyncio.to_thread(raw_session, deployment.endpoint, user, password)
        )
        impostor.serve()
        try:

            def operator_view() -> tuple[object, object, list[str]]:
                with deployment.client("operator" if deployment.secured else None) as client:
                    time.sleep(0.3)  # the impostor's declarations have propagated
                    outcomes: list[object] = []
                    for call in (lambda: client.status("x"), lambda: client.command("x", "stop")):
                        try:
                            outcomes.append(call())
                        except ConflictingReplies as exc:
                            outcomes.append(exc)
                    return outcomes[0], outcomes[1], client.actuators()

            status, command, alive = await asyncio.to_thread(operator_view)
        finally:
            await asyncio.to_thread(impostor.close)
        if deployment.secured:
            assert isinstance(status, StatusPayload) and status.state is AxisState.IDLE
            assert not isinstance(command, ConflictingReplies) and not command.ok  # type: ignore[attr-defined]
            assert alive == ["x"], "a ghost actuator was announced"
            assert impostor.answered == [], (user, impostor.answered)
        else:  # the attack reaches the client, which refuses both replies
            assert isinstance(status, ConflictingReplies) and isinstance(
                command, ConflictingReplies
            )
            assert "ghost" in alive
            assert impostor.answered


async def test_fake_state_put_by_another_session_is_dropped(deployment: Deployment) -> None:
    received: list[BaseModel] = []
    malformed: list[str] = []
    seen_real = threading.Event()

    def on_payload(payload: BaseModel) -> None:
        received.append(payload)
        if isinstance(payload, StatusPayload) and payload.reason == "real":
            seen_real.set()

    client = await asyncio.to_thread(deployment.client, "operator" if deployment.secured else None)
    try:
        client.subscribe("status", on_payload, lambda key, exc: malformed.append(str(exc)))
        for user, password in attacker_credentials(deployment):
            attacker = await asyncio.to_thread(raw_session, deployment.endpoint, user, password)
            try:
                await asyncio.sleep(0.3)
                forged = StatusPayload(
                    actuator="x", state=AxisState.FAULT, reason="forged", time_unix_s=time.time()
                )
                attacker.put("piezo/x/status", forged.model_dump_json())
                # Keyed by the payload's field, this would have shown actuator y as faulted.
                attacker.put(
                    "piezo/x/status", forged.model_copy(update={"actuator": "y"}).model_dump_json()
                )
                await asyncio.sleep(0.3)
            finally:
                await asyncio.to_thread(attacker.close)
        real = StatusPayload(actuator="x", state=AxisState.IDLE, reason="real", time_unix_s=0.0)
        for _ in range(100):  # the daemon's own put, until the subscription has it
            deployment.surface.publisher.on_status(
                real.model_copy(update={"time_unix_s": time.time()})
            )
            if await asyncio.to_thread(seen_real.wait, 0.2):
                break
        assert seen_real.is_set()
    finally:
        await asyncio.to_thread(client.close)
    forged_seen = [p for p in received if getattr(p, "reason", None) == "forged"]
    if deployment.secured:
        assert forged_seen == [] and malformed == []
    else:
        assert forged_seen, "the open deployment should show the attack"
        assert all(p.actuator == "x" for p in received)  # type: ignore[attr-defined]
        assert any("names actuator 'y'" in m for m in malformed), malformed
