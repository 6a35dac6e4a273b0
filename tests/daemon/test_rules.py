"""The command rules are one table: the axis's, the test double's and docs/daemon.md's."""

from __future__ import annotations

from pathlib import Path

import pytest

from piezo_ilc.service.api.models import AxisState, CommandName
from piezo_ilc.service.axis.rules import (
    COMMAND_RULES,
    TRANSITIONS,
    AxisFacts,
    TaskCondition,
    check_command,
    transition_allowed,
)
from piezo_ilc.service.errors import CommandRejected
from tests.operator.fake_axis import FakeAxis

DOCS = Path(__file__).resolve().parents[2] / "docs" / "daemon.md"


def _docs_table() -> dict[str, tuple[str, str, str]]:
    lines = DOCS.read_text(encoding="utf-8").splitlines()
    start = lines.index("| command | allowed in | campaign task | effect |")
    rows = {}
    for line in lines[start + 2 :]:
        if not line.startswith("|"):
            break
        command, states, task, effect = (cell.strip() for cell in line.strip("|").split("|"))
        rows[command.strip("`")] = (states, task, effect)
    return rows


def _states_text(states: frozenset[AxisState]) -> str:
    if states == frozenset(AxisState):
        return "any"
    return ", ".join(s.value for s in AxisState if s in states)


def test_the_docs_table_is_the_rule_table() -> None:
    documented = _docs_table()
    assert set(documented) == {c.value for c in CommandName}
    for command, rule in COMMAND_RULES.items():
        states, task, effect = documented[command.value]
        assert states == _states_text(rule.states), command
        assert task == rule.task.value, command
        assert effect == rule.effect, command


@pytest.mark.parametrize("state", list(AxisState))
@pytest.mark.parametrize("task_running", [False, True])
@pytest.mark.parametrize("has_campaign", [False, True])
@pytest.mark.parametrize("operating", [False, True])
def test_the_test_double_follows_the_rules(
    state: AxisState, task_running: bool, has_campaign: bool, operating: bool
) -> None:
    facts = AxisFacts(state, task_running, has_campaign, operating=operating)
    for command in CommandName:
        fake = FakeAxis("x")
        fake.force(facts)
        allowed = COMMAND_RULES[command].allows(facts)
        try:
            check_command(command, facts, "x")
        except CommandRejected:
            assert not allowed
        else:
            assert allowed
        assert fake.would_accept(command) is allowed


def test_start_while_running_says_so() -> None:
    facts = AxisFacts(AxisState.RUNNING, task_running=True, has_campaign=True)
    with pytest.raises(CommandRejected, match="already running"):
        check_command(CommandName.START, facts, "x")
    with pytest.raises(CommandRejected, match="shut down"):
        check_command(CommandName.START, AxisFacts(AxisState.IDLE, False, False, True), "x")
    check_command(CommandName.ESTOP, AxisFacts(AxisState.IDLE, False, False, True), "x")


def test_every_state_can_fault_stop_and_go_idle() -> None:
    for state in AxisState:
        for target in (AxisState.FAULT, AxisState.STOPPED, AxisState.IDLE, state):
            assert transition_allowed(state, target)
    assert not transition_allowed(AxisState.IDLE, AxisState.RUNNING)
    assert not transition_allowed(AxisState.PAUSED, AxisState.LEARNING)
    assert set(TRANSITIONS) == set(AxisState)
    assert {r.task for r in COMMAND_RULES.values()} <= set(TaskCondition)


def test_operation_beside_campaigns() -> None:
    """Moves start from rest or from operation, never during a campaign; a campaign
    starts only from rest; zero only with nothing running."""
    at_rest = AxisFacts(AxisState.IDLE, task_running=False, has_campaign=True)
    holding = AxisFacts(AxisState.HOLDING, task_running=True, has_campaign=False,
                        operating=True)
    campaign = AxisFacts(AxisState.RUNNING, task_running=True, has_campaign=True)
    recovering = AxisFacts(AxisState.FAULT, task_running=True, has_campaign=True)
    for command in (CommandName.MOVE, CommandName.JOG, CommandName.HOLD):
        check_command(command, at_rest, "x")
        check_command(command, holding, "x")
        for busy in (campaign, recovering):
            with pytest.raises(CommandRejected, match="not during a campaign"):
                check_command(command, busy, "x")
    with pytest.raises(CommandRejected, match="operating"):
        check_command(CommandName.START, holding, "x")
    with pytest.raises(CommandRejected):
        check_command(CommandName.ZERO, holding, "x")
    check_command(CommandName.ZERO, at_rest, "x")
    check_command(CommandName.STOP, holding, "x")
    for state in (AxisState.MOVING, AxisState.JOGGING, AxisState.HOLDING):
        assert transition_allowed(AxisState.IDLE, state)
        assert not transition_allowed(state, AxisState.RUNNING)
        assert not transition_allowed(state, AxisState.CONNECTING)
        assert not transition_allowed(AxisState.PAUSED, state)


@pytest.mark.parametrize("state", list(AxisState))
def test_an_estop_latch_refuses_motion_and_campaigns_whatever_the_state(
    state: AxisState,
) -> None:
    """Issue 18: the axis's own latch (or the board's) refuses move, jog, hold, zero,
    start and resume, also in FAULT, where move was allowed; stop, abort, estop, set and
    clear_fault stay as the state allows them."""
    latched = AxisFacts(state, task_running=False, has_campaign=True, estop_latched=True)
    free = AxisFacts(state, task_running=False, has_campaign=True)
    motion = {CommandName.MOVE, CommandName.JOG, CommandName.HOLD, CommandName.ZERO,
              CommandName.START, CommandName.RESUME}
    for command in CommandName:
        rule = COMMAND_RULES[command]
        assert rule.refused_while_estopped is (command in motion)
        if command in motion:
            assert not rule.allows(latched)
            with pytest.raises(CommandRejected, match=r"e-stop .* is latched; clear_fault"):
                check_command(command, latched, "x")
        else:
            assert rule.allows(latched) is rule.allows(free)
    fake = FakeAxis("x")
    fake.force(latched)
    assert all(not fake.would_accept(c) for c in motion)
