"""The Zenoh surface against fake axes, queried through the operator client (loopback)."""

from __future__ import annotations

import asyncio
import json
import time
from collections.abc import AsyncIterator, Callable
from typing import Any, TypeVar

import pytest
import pytest_asyncio
import zenoh
from pydantic import BaseModel

from piezo_ilc.service.api.models import (
    AxisState,
    CommandReply,
    JogParams,
    MoveParams,
    SetParams,
    TrialMetricsPayload,
    TrialPayload,
    WaveformPayload,
)
from piezo_ilc.service.zenoh_api.client import OperatorClient
from piezo_ilc.service.zenoh_api.errors import NoReply, QueryRefused, UnknownActuator
from piezo_ilc.service.zenoh_api.server import OperatorSurface
from piezo_ilc.service.zenoh_api.settings import CommandAccess, ZenohSettings
from tests.conftest import free_tcp_port
from tests.operator.fake_axis import FakeAxis
from tests.operator.rig import wait_for

T = TypeVar("T")


async def call(fn: Callable[..., T], *args: Any) -> T:
    """Run a blocking client call off the loop that serves the queries."""
    return await asyncio.to_thread(fn, *args)


class Stack:
    def __init__(
        self, surface: OperatorSurface, client: OperatorClient, axes: dict[str, FakeAxis]
    ) -> None:
        self.surface, self.client, self.axes = surface, client, axes


async def make_stack(
    access: CommandAccess = CommandAccess.FULL, command_timeout_s: float = 20.0
) -> Stack:
    port = free_tcp_port()
    axes = {"a": FakeAxis("a"), "b": FakeAxis("b")}
    settings = ZenohSettings(listen=[f"tcp/127.0.0.1:{port}"], commands=access)
    surface = OperatorSurface(axes, settings)
    await surface.start()
    client = await call(
        lambda: OperatorClient(
            ZenohSettings(connect=[f"tcp/127.0.0.1:{port}"]), command_timeout_s=command_timeout_s
        )
    )
    return Stack(surface, client, axes)


async def close_stack(stack: Stack) -> None:
    await call(stack.client.close)
    await stack.surface.close()


@pytest_asyncio.fixture
async def stack() -> AsyncIterator[Stack]:
    made = await make_stack()
    try:
        yield made
    finally:
        await close_stack(made)


async def test_commands_follow_the_axis_state_machine(stack: Stack) -> None:
    client, axis = stack.client, stack.axes["a"]
    reply = await call(client.command, "a", "start")
    assert reply == CommandReply(ok=True, command="start", actuator="a", state=AxisState.RUNNING)
    again = await call(client.command, "a", "start")
    assert not again.ok
    assert (again.reason or "").startswith("start is not allowed while a is running")
    assert again.state is AxisState.RUNNING
    for name, state in (
        ("pause", AxisState.PAUSED),
        ("resume", AxisState.RUNNING),
        ("stop", AxisState.STOPPED),
    ):
        reply = await call(client.command, "a", name)
        assert reply.ok and reply.state is state, reply
    wrong = await call(client.command, "a", "resume")
    assert not wrong.ok and "not allowed while a is stopped" in (wrong.reason or "")
    assert axis.calls == ["start", "start", "pause", "resume", "stop", "resume"]
    assert stack.axes["b"].calls == []  # one actuator's commands never reach another


async def test_bad_commands_get_a_reason_and_never_reach_the_axis(stack: Stack) -> None:
    client, axis = stack.client, stack.axes["a"]
    cases = {
        ("frobnicate", b""): "unknown command 'frobnicate'",
        ("start", b'{"force": true}'): "start takes no arguments",
        ("set", b"{}"): "at least one of learning_gain",
        ("set", b"not json"): "set refused: arguments: Invalid JSON",
        ("set", b'{"learning_gain": -1}'): "set refused: learning_gain -1 is not > 0",
        ("set", b'{"step_frequencies_hz": [NaN]}'): "step_frequencies_hz[0] nan is not a finite",
        ("set", b'{"step_frequencies_hz": [1e9]}'): "[0] 1e+09 is outside [-100, 100]",
        ("set", b'{"gain": 1}'): "gain: unknown key",
    }
    for (name, payload), expected in cases.items():
        reply = await call(client.command_raw, "a", name, payload)
        assert not reply.ok, (name, payload)
        assert expected in (reply.reason or ""), (name, payload, reply.reason)
    assert axis.calls == []


async def test_set_passes_bounded_params_and_the_axis_reason(stack: Stack) -> None:
    client, axis = stack.client, stack.axes["a"]
    params = SetParams(learning_gain=1.0e8, step_frequencies_hz=[1.0, 10.0])
    assert (await call(client.command, "a", "set", params)).ok
    assert axis.params == [params]
    too_high = await call(client.command, "a", "set", SetParams(learning_gain=1.0e9))
    assert not too_high.ok and "convergence bound" in (too_high.reason or "")


async def test_move_jog_hold_zero_reach_the_axis_with_their_arguments(stack: Stack) -> None:
    client, axis = stack.client, stack.axes["a"]
    move = MoveParams(position_m=25e-6, max_step_frequency_hz=10.0)
    reply = await call(client.command, "a", "move", move)
    assert reply.ok and reply.state is AxisState.MOVING, reply
    jog = JogParams(velocity_m_per_s=-20e-6)
    assert (await call(client.command, "a", "jog", jog)).state is AxisState.JOGGING
    assert (await call(client.command, "a", "hold")).state is AxisState.HOLDING
    assert axis.params == [move, jog]
    started = await call(client.command, "a", "start")
    assert not started.ok and "operating" in (started.reason or "")
    zero = await call(client.command, "a", "zero")
    assert not zero.ok and "not allowed while a is holding" in (zero.reason or "")
    assert (await call(client.command, "a", "stop")).ok
    assert (await call(client.command, "a", "zero")).ok
    bad = {
        ("move", b"{}"): "position_m: Field required",
        ("move", b'{"position_m": NaN}'): "move refused: position_m nan is not a finite",
        ("move", b'{"position_m": 1e-6, "max_step_frequency_hz": 0}'): "0 is outside [1, 100]",
        ("move", b'{"position_m": 1e-6, "max_step_frequency_hz": 5e-324}'): "outside [1, 100]",
        ("jog", b'{"velocity_m_per_s": -5e-324}'): "outside",
        ("jog", b'{"velocity_m_per_s": 0}'): "non-zero velocity",
        ("hold", b'{"now": true}'): "hold takes no arguments",
    }
    for (name, payload), expected in bad.items():
        reply = await call(client.command_raw, "a", name, payload)
        assert not reply.ok and expected in (reply.reason or ""), (name, reply.reason)
    assert axis.calls == ["move", "jog", "hold", "start", "zero", "stop", "zero"]


async def test_unknown_actuator_names_the_live_ones(stack: Stack) -> None:
    with pytest.raises(UnknownActuator) as caught:
        await call(stack.client.command, "zz", "start")
    assert caught.value.known == ["a", "b"]
    assert await call(stack.client.actuators) == ["a", "b"]
    assert await call(stack.client.daemons) == [stack.surface.daemon_id]


async def test_read_only_refuses_commands_but_answers_reads() -> None:
    stack = await make_stack(CommandAccess.READ_ONLY)
    try:
        reply = await call(stack.client.command, "a", "estop")
        assert not reply.ok and "read-only" in (reply.reason or "")
        assert stack.axes["a"].calls == []
        status = await call(stack.client.status, "a")
        assert status.state is AxisState.IDLE
    finally:
        await close_stack(stack)


async def test_disabled_commands_have_no_queryable() -> None:
    stack = await make_stack(CommandAccess.DISABLED, command_timeout_s=1.0)
    try:
        with pytest.raises(NoReply):
            await call(stack.client.command, "a", "start")
        assert stack.axes["a"].calls == []
        assert len((await call(stack.client.history, "a", 2)).trials) == 2
    finally:
        await close_stack(stack)


async def test_history_limits_and_read_errors(stack: Stack) -> None:
    client = stack.client
    reply = await call(client.history, "a", 2)
    assert reply.actuator == "a" and [t.trial_index for t in reply.trials] == [1, 2]
    assert len((await call(client.history, "a")).trials) == 3
    with pytest.raises(QueryRefused, match="limit must be within"):
        await call(client.history, "a", 0)

    def raw_history() -> list[zenoh.Reply]:
        return list(client.session.get("piezo/a/history?limit=abc", timeout=10.0))

    replies = await call(raw_history)
    assert len(replies) == 1 and replies[0].err is not None
    assert "limit must be an integer" in json.loads(replies[0].err.payload.to_bytes())["reason"]
    with pytest.raises(QueryRefused, match="no tables yet"):
        await call(client.waveform, "a")
    waveform = WaveformPayload(
        actuator="a",
        iteration=3,
        table_crc32=0xDEADBEEF,
        table_length=1024,
        bank=1,
        theta=[1.0, 2.0],
        basis=["slope", "fourier"],
    )
    stack.surface.publisher.on_waveform(waveform)
    assert await call(client.waveform, "a") == waveform


async def test_published_payloads_reach_a_subscriber_and_malformed_ones_are_counted(
    stack: Stack,
) -> None:
    received: list[BaseModel] = []
    malformed: list[str] = []
    stack.client.subscribe("trial", received.append, lambda key, exc: malformed.append(key))
    trial = TrialPayload(
        actuator="b",
        campaign_id=1,
        trial_index=0,
        iteration=0,
        profile="constant 10 Hz",
        mean_step_frequency_hz=10.0,
        samples_received=10_000,
        samples_lost=0,
        metrics=TrialMetricsPayload(
            rms_error_m=1e-8,
            rms_trend_deviation_m=2e-9,
            slope=0.0,
            max_abs_error_m=3e-8,
            sample_count=10_000,
            alpha_coverage_rad=62.8,
        ),
        update_applied=True,
        time_unix_s=time.time(),
    )

    # The subscription may take a moment to reach the daemon's session: publish until seen.
    async def publish_until_seen() -> None:
        while not received:
            stack.surface.publisher.on_trial(trial)
            await asyncio.sleep(0.1)

    await asyncio.wait_for(publish_until_seen(), 20)
    assert received[0] == trial
    stack.client.session.put("piezo/b/trial", b'{"actuator": "b"}')  # not a TrialPayload
    await wait_for(lambda: bool(malformed), "malformed sample reported", 20)
    assert malformed == ["piezo/b/trial"]


async def test_liveliness_goes_away_when_the_surface_closes() -> None:
    stack = await make_stack()
    try:
        assert await call(stack.client.actuators) == ["a", "b"]
        await stack.surface.close()
        await stack.surface.close()  # idempotent

        for _ in range(200):  # tokens vanish once the undeclaration has propagated
            if not await call(stack.client.actuators):
                break
            await asyncio.sleep(0.1)
        else:
            raise AssertionError("liveliness tokens still present 20 s after close")
    finally:
        await close_stack(stack)


async def test_close_answers_a_command_in_flight(stack: Stack) -> None:
    axis = stack.axes["a"]
    axis.gate = asyncio.Event()  # start blocks until the test releases it (never)
    pending = asyncio.ensure_future(call(stack.client.command, "a", "start"))
    await wait_for(lambda: "start" in axis.calls, "start reached the axis", 20)
    await stack.surface.close()
    reply = await asyncio.wait_for(pending, 20)
    assert not reply.ok and reply.reason == "the daemon is shutting down"


async def test_close_lets_a_command_in_flight_finish_within_the_grace(stack: Stack) -> None:
    axis = stack.axes["a"]
    axis.gate = asyncio.Event()
    pending = asyncio.ensure_future(call(stack.client.command, "a", "start"))
    await wait_for(lambda: "start" in axis.calls, "start reached the axis", 20)
    closing = asyncio.ensure_future(stack.surface.close())
    await asyncio.sleep(0.2)
    axis.gate.set()  # the command completes while the surface is closing
    await closing
    reply = await asyncio.wait_for(pending, 20)
    assert reply.ok and reply.state is AxisState.RUNNING


async def test_wildcard_commands_are_refused_by_every_actuator(stack: Stack) -> None:
    def query(selector: str) -> list[tuple[str, CommandReply]]:
        return [
            (str(r.ok.key_expr), CommandReply.model_validate_json(r.ok.payload.to_bytes()))
            for r in stack.client.session.get(
                selector, timeout=10.0, consolidation=zenoh.ConsolidationMode.NONE
            )
            if r.ok is not None
        ]

    replies = sorted(await call(query, "piezo/*/cmd/start"))
    assert [key for key, _ in replies] == ["piezo/a/cmd/start", "piezo/b/cmd/start"]
    for _, reply in replies:
        assert not reply.ok and "without wildcards" in (reply.reason or "")
    [(key, reply)] = await call(query, "piezo/a/cmd/**")
    assert key == "piezo/a/cmd/invalid" and not reply.ok
    assert stack.axes["a"].calls == [] and stack.axes["b"].calls == []
