"""A small but real implementation of the axis interface the Zenoh surface drives.

It keeps a state machine with the same rules as ``service.axis.Axis`` for the commands
the tests use, records every call, and can hold a command open (``gate``) to test
shutdown with a command in flight.
"""

from __future__ import annotations

import asyncio
import time

from piezo_ilc.service.api.models import AxisState, HistoryEntry, SetParams, StatusPayload
from piezo_ilc.service.errors import CommandRejected
from piezo_ilc.service.learning import DEFAULT_SHEAR_GAIN


class FakeAxis:
    def __init__(self, name: str, trials: int = 3) -> None:
        self.name = name
        self._state = AxisState.IDLE
        self.calls: list[str] = []
        self.params: list[SetParams] = []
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
        return self._state

    def status(self) -> StatusPayload:
        return StatusPayload(actuator=self.name, state=self._state, time_unix_s=time.time())

    def history(self, limit: int = 100) -> list[HistoryEntry]:
        if limit < 1:
            raise CommandRejected(f"history limit must be >= 1, got {limit}")
        return self._history[-limit:]

    def _require(self, command: str, *states: AxisState) -> None:
        self.calls.append(command)
        if self._state not in states:
            raise CommandRejected(
                f"{command} is not allowed while {self.name} is {self._state.value}"
            )

    async def start(self) -> None:
        self._require("start", AxisState.IDLE, AxisState.STOPPED, AxisState.FAULT)
        if self.gate is not None:
            await self.gate.wait()
        self._state = AxisState.RUNNING

    async def pause(self) -> None:
        self._require("pause", AxisState.RUNNING)
        self._state = AxisState.PAUSED

    async def resume(self) -> None:
        self._require("resume", AxisState.PAUSED)
        self._state = AxisState.RUNNING

    async def stop(self) -> None:
        self._require("stop", AxisState.RUNNING, AxisState.PAUSED)
        self._state = AxisState.STOPPED

    async def abort(self) -> None:
        self._require("abort", AxisState.RUNNING, AxisState.PAUSED, AxisState.STOPPED)
        self._state = AxisState.IDLE

    async def estop(self) -> None:
        self.calls.append("estop")
        self._state = AxisState.FAULT

    async def set_params(self, params: SetParams) -> None:
        self.calls.append("set")
        if params.learning_gain is not None and params.learning_gain >= 2 / DEFAULT_SHEAR_GAIN:
            raise CommandRejected(
                f"set refused: learning_gain {params.learning_gain:g} is outside the "
                f"convergence bound 0 < gamma < 2/c = {2 / DEFAULT_SHEAR_GAIN:g}"
            )
        self.params.append(params)
