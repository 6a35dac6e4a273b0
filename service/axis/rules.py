"""The axis's rules, as data: which command is allowed when, and which state follows which.

One table for the operator commands (used by ``Axis``, by every test double, and checked
against the table in docs/daemon.md by a test) and one for the lifecycle transitions
(``Axis`` refuses any other, so a runner bug cannot put an axis in an impossible state).
"""

from __future__ import annotations

from collections.abc import Mapping
from dataclasses import dataclass
from enum import StrEnum
from types import MappingProxyType

from piezo_ilc.service.api.models import AxisState, CommandName
from piezo_ilc.service.errors import CommandRejected

IDLE, CONNECTING, UPLOADING = AxisState.IDLE, AxisState.CONNECTING, AxisState.UPLOADING
RUNNING, LEARNING, PAUSED = AxisState.RUNNING, AxisState.LEARNING, AxisState.PAUSED
FAULT, STOPPED = AxisState.FAULT, AxisState.STOPPED
MOVING, JOGGING, HOLDING = AxisState.MOVING, AxisState.JOGGING, AxisState.HOLDING

ALL_STATES = frozenset(AxisState)
CAMPAIGN_ACTIVE = frozenset({CONNECTING, UPLOADING, RUNNING, LEARNING})
OPERATING = frozenset({MOVING, JOGGING, HOLDING})
AT_REST = frozenset({IDLE, STOPPED, FAULT})


class TaskCondition(StrEnum):
    """What a command needs of the axis's campaign task besides the state."""

    ANY = "any"
    RUNNING = "running"  # the campaign task must be running
    NOT_RUNNING = "not running"  # it must not be
    RUNNING_OR_CAMPAIGN = "running, or an unfinished campaign"
    NO_CAMPAIGN = "none, or the operation"  # no campaign task (the operation's may run)


@dataclass(frozen=True)
class AxisFacts:
    """What the command rules look at."""

    state: AxisState
    task_running: bool
    has_campaign: bool
    shut_down: bool = False
    operating: bool = False  # the running task is the operation (move, jog, hold)
    # the axis's own e-stop latch (set the moment the e-stop command arrives) or the board's
    # (its latest heartbeat); either refuses motion and campaigns until clear_fault
    estop_latched: bool = False


@dataclass(frozen=True)
class CommandRule:
    """When ``command`` is allowed, what it does, and how a refusal says so."""

    command: CommandName
    states: frozenset[AxisState]
    task: TaskCondition
    effect: str
    allowed_hint: str
    refused_while_estopped: bool = False  # motion and campaign commands

    def task_allows(self, facts: AxisFacts) -> bool:
        if self.task is TaskCondition.RUNNING:
            return facts.task_running
        if self.task is TaskCondition.NOT_RUNNING:
            return not facts.task_running
        if self.task is TaskCondition.RUNNING_OR_CAMPAIGN:
            return facts.task_running or facts.has_campaign
        if self.task is TaskCondition.NO_CAMPAIGN:
            return facts.operating or not facts.task_running
        return True

    def estop_allows(self, facts: AxisFacts) -> bool:
        return not (self.refused_while_estopped and facts.estop_latched)

    def allows(self, facts: AxisFacts) -> bool:
        return facts.state in self.states and self.task_allows(facts) and self.estop_allows(facts)


def _rule(
    command: CommandName,
    states: frozenset[AxisState],
    task: TaskCondition,
    effect: str,
    allowed_hint: str,
    *,
    motion: bool = False,
) -> tuple[CommandName, CommandRule]:
    """A rule; ``motion``: the command makes the board walk (refused while an e-stop is
    latched, and its effect says so)."""
    if motion:
        effect = f"{effect}; {ESTOP_REFUSAL}"
    return command, CommandRule(command, states, task, effect, allowed_hint, motion)


# Whatever the last heartbeat said: the axis latches its own e-stop before any reply, so a
# move a millisecond after an e-stop (before the board's heartbeat shows it) is refused too.
ESTOP_REFUSAL = "refused while an e-stop is latched, the axis's or the board's (clear_fault first)"


COMMAND_RULES: Mapping[CommandName, CommandRule] = MappingProxyType(
    dict(
        [
            _rule(
                CommandName.START,
                frozenset({IDLE, STOPPED, FAULT}),
                TaskCondition.NOT_RUNNING,
                "continue the unfinished campaign, or open a new one",
                "allowed when idle, stopped or faulted",
                motion=True,
            ),
            _rule(
                CommandName.PAUSE,
                CAMPAIGN_ACTIVE,
                TaskCondition.RUNNING,
                "pause after the current trial has been learned from and committed",
                "allowed while a campaign is running",
            ),
            _rule(
                CommandName.RESUME,
                frozenset({PAUSED}),
                TaskCondition.RUNNING,
                "continue the paused campaign",
                "allowed when paused",
                motion=True,
            ),
            _rule(
                CommandName.STOP,
                ALL_STATES,
                TaskCondition.RUNNING,
                "discard the running trial (or motion), halt the board (f_α 0, stop, "
                "disable); the campaign stays resumable → stopped",
                "nothing is running",
            ),
            _rule(
                CommandName.ABORT,
                ALL_STATES,
                TaskCondition.RUNNING_OR_CAMPAIGN,
                "as stop, and mark the campaign aborted → idle",
                "there is no campaign to abort",
            ),
            _rule(
                CommandName.ESTOP,
                ALL_STATES,
                TaskCondition.ANY,
                "the axis latches its e-stop and the ESTOP frame goes out at once (on the bus "
                "without a session too), bypassing every queue and lock; then the task is "
                "cancelled → fault",
                "always allowed",
            ),
            _rule(
                CommandName.CLEAR_FAULT,
                frozenset({FAULT, STOPPED, IDLE}),
                TaskCondition.NOT_RUNNING,
                "clear the fault bits latched on the board (an e-stop among them) and the "
                "axis's e-stop latch: the daemon never clears an e-stop on its own",
                "allowed when faulted, stopped or idle with nothing running",
            ),
            _rule(
                CommandName.SET,
                ALL_STATES,
                TaskCondition.ANY,
                "γ (checked against 0 < γĉ < 2), cycles per trial, frequencies, learning in "
                "operation on/off; validated completely before anything changes; applies "
                "from the next trial (or window)",
                "always allowed",
            ),
            _rule(
                CommandName.MOVE,
                AT_REST | OPERATING,
                TaskCondition.NO_CAMPAIGN,
                "walk to an absolute position [m] (optional lower f_α bound) on a planned "
                "trajectory, then hold it → moving, holding; refused beyond the soft limits",
                "allowed when idle, stopped, faulted or operating (not during a campaign)",
                motion=True,
            ),
            _rule(
                CommandName.JOG,
                AT_REST | OPERATING,
                TaskCondition.NO_CAMPAIGN,
                "walk at a velocity [m/s] until hold or stop; it brakes to rest at the soft "
                "limit ahead → jogging, holding",
                "allowed when idle, stopped, faulted or operating (not during a campaign)",
                motion=True,
            ),
            _rule(
                CommandName.HOLD,
                AT_REST | OPERATING,
                TaskCondition.NO_CAMPAIGN,
                "hold the position: a move or jog brakes to rest and the loop holds where it "
                "stopped; at rest, hold the current position → holding",
                "allowed when idle, stopped, faulted or operating (not during a campaign)",
                motion=True,
            ),
            _rule(
                CommandName.ZERO,
                AT_REST,
                TaskCondition.NOT_RUNNING,
                "make the current position the user's zero (an offset the daemon stores in "
                "the ledger; the board's counts and the soft limits stay in the machine "
                'frame, see "Machine frame" below); targets refer to it',
                "allowed at rest (idle, stopped or faulted, nothing running)",
                motion=True,
            ),
        ]
    )
)


def check_command(command: CommandName, facts: AxisFacts, axis_name: str) -> None:
    """Raise CommandRejected with the reason unless ``command`` is allowed now."""
    if facts.shut_down and command is not CommandName.ESTOP:
        raise CommandRejected(f"{axis_name} is shut down")
    rule = COMMAND_RULES[command]
    if not rule.estop_allows(facts):
        raise CommandRejected(
            f"{command.value} refused: an e-stop of {axis_name} (the axis's or the board's) "
            "is latched; clear_fault first"
        )
    if not rule.allows(facts):
        hint = rule.allowed_hint
        if not rule.task_allows(facts) and rule.task is TaskCondition.NOT_RUNNING:
            hint = (
                "the axis is operating (stop it first)"
                if facts.operating
                else "it is already running (use resume when paused)"
            )
        raise CommandRejected(
            f"{command.value} is not allowed while {axis_name} is {facts.state.value}; {hint}"
        )


# Lifecycle transitions an axis may make (from -> to). Everything an axis does goes
# through one of these; FAULT, STOPPED and IDLE are reachable from every state because
# a fault, a stop or an abort may come at any moment. Operation (moving, jogging,
# holding) starts from rest and moves among its own states only: a campaign starts
# again from rest.
_ALWAYS = frozenset({FAULT, STOPPED, IDLE})
TRANSITIONS: Mapping[AxisState, frozenset[AxisState]] = MappingProxyType(
    {
        IDLE: _ALWAYS | {CONNECTING} | OPERATING,
        STOPPED: _ALWAYS | {CONNECTING} | OPERATING,
        # upload: after a table mismatch the campaign uploads again
        FAULT: _ALWAYS | {CONNECTING, UPLOADING, PAUSED} | OPERATING,
        MOVING: _ALWAYS | OPERATING,
        JOGGING: _ALWAYS | OPERATING,
        HOLDING: _ALWAYS | OPERATING,
        CONNECTING: _ALWAYS | {CONNECTING, UPLOADING, RUNNING, PAUSED},
        UPLOADING: _ALWAYS | {CONNECTING, RUNNING, PAUSED},
        RUNNING: _ALWAYS | {CONNECTING, LEARNING, PAUSED},
        LEARNING: _ALWAYS | {CONNECTING, UPLOADING, RUNNING, PAUSED},
        PAUSED: _ALWAYS | {CONNECTING},
    }
)


def transition_allowed(current: AxisState, new: AxisState) -> bool:
    """True when an axis may go from ``current`` to ``new`` (staying put always may)."""
    return new is current or new in TRANSITIONS[current]
