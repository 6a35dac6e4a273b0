"""A small but real implementation of the axis interface the Zenoh surface drives.

It keeps the axis's lifecycle facts and decides every command with the axis's own rule
table (``service.axis.rules``), records every call, and can hold a command open (``gate``)
to test shutdown with a command in flight.
"""

from __future__ import annotations

import asyncio
import time

from piezo_ilc.service.api.models import (
    AxisState,
    CommandName,
    HistoryEntry,
    JogParams,
    MoveParams,
    SetParams,
    StatusPayload,
)
from piezo_ilc.service.axis.rules import COMMAND_RULES, AxisFacts, check_command
from piezo_ilc.service.errors import CommandRejected
from piezo_ilc.service.learning import DEFAULT_SHEAR_GAIN


class FakeAxis:
    def __init__(self, name: str, trials: int = 3) -> None:
        self.name = name
        self._facts = AxisFacts(AxisState.IDLE, task_running=False, has_campaign=False)
        self.calls: list[str] = []
        self.params: list[SetParams | MoveParams | JogParams] = []
        self.gate: asyncio.Event | None = None  # when set by a test, start waits on it
        self._history = [
            HistoryEntry(
                campaign_id=1,
                trial_index=i,
                iteration=i,
                profile="constant 10 Hz",
                mean_step_frequency_hz=10.0,
                samples_received=1000,
                samples_lost=0,
                metrics=None,
                update_applied=True,
                reason=None,
                time_unix_s=1.0e9 + i,
            )
            for i in range(trials)
        ]

    @property
    def state(self) -> AxisState:
        return self._facts.state

    def force(self, facts: AxisFacts) -> None:
        """Put the double in any lifecycle situation (tests of the rules)."""
        self._facts = facts

    def would_accept(self, command: CommandName) -> bool:
        return COMMAND_RULES[command].allows(self._facts)

    def status(self) -> StatusPayload:
        return StatusPayload(actuator=self.name, state=self.state, time_unix_s=time.time())

    def history(self, limit: int = 100) -> list[HistoryEntry]:
        if limit < 1:
            raise CommandRejected(f"history limit must be >= 1, got {limit}")
        return self._history[-limit:]

    def _command(self, command: CommandName) -> None:
        self.calls.append(command.value)
        check_command(command, self._facts, self.name)

    def _become(self, state: AxisState, task_running: bool, has_campaign: bool,
                estop_latched: bool | None = None) -> None:
        latched = self._facts.estop_latched if estop_latched is None else estop_latched
        self._facts = AxisFacts(state, task_running, has_campaign, estop_latched=latched)

    async def start(self) -> None:
        self._command(CommandName.START)
        if self.gate is not None:
            await self.gate.wait()
        self._become(AxisState.RUNNING, task_running=True, has_campaign=True)

    async def pause(self) -> None:
        self._command(CommandName.PAUSE)
        self._become(AxisState.PAUSED, task_running=True, has_campaign=True)

    async def resume(self) -> None:
        self._command(CommandName.RESUME)
        self._become(AxisState.RUNNING, task_running=True, has_campaign=True)

    async def stop(self) -> None:
        self._command(CommandName.STOP)
        self._become(AxisState.STOPPED, task_running=False, has_campaign=True)

    async def abort(self) -> None:
        self._command(CommandName.ABORT)
        self._become(AxisState.IDLE, task_running=False, has_campaign=False)

    def estop_frame_now(self) -> None:
        self.frames_now = getattr(self, "frames_now", 0) + 1

    async def estop(self) -> None:
        self._command(CommandName.ESTOP)
        self._become(AxisState.FAULT, task_running=False, has_campaign=self._facts.has_campaign,
                     estop_latched=True)

    async def clear_fault(self) -> None:
        self._command(CommandName.CLEAR_FAULT)
        after = AxisState.STOPPED if self._facts.has_campaign else AxisState.IDLE
        self._become(after, task_running=False, has_campaign=self._facts.has_campaign,
                     estop_latched=False)

    async def set_params(self, params: SetParams) -> None:
        self._command(CommandName.SET)
        if params.learning_gain is not None and params.learning_gain >= 2 / DEFAULT_SHEAR_GAIN:
            raise CommandRejected(
                f"set refused: learning_gain {params.learning_gain:g} is outside the "
                f"convergence bound 0 < gamma < 2/c = {2 / DEFAULT_SHEAR_GAIN:g}"
            )
        self.params.append(params)

    def _operate(self, command: CommandName, state: AxisState) -> None:
        self._command(command)
        self._facts = AxisFacts(state, task_running=True,
                                has_campaign=self._facts.has_campaign, operating=True,
                                estop_latched=self._facts.estop_latched)

    async def move(self, params: MoveParams) -> None:
        self._operate(CommandName.MOVE, AxisState.MOVING)
        self.params.append(params)

    async def jog(self, params: JogParams) -> None:
        self._operate(CommandName.JOG, AxisState.JOGGING)
        self.params.append(params)

    async def hold(self) -> None:
        self._operate(CommandName.HOLD, AxisState.HOLDING)

    async def zero(self) -> None:
        self._command(CommandName.ZERO)
