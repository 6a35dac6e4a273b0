"""The daemon's view of one board: a session over a python-can bus shared per channel.

Several axes on one physical bus share one python-can bus object (``BusPool``); each axis
holds one ``BoardSession`` (a ``drivers.client.BoardClient`` behind a narrow protocol, so
the axis's loop reads as the procedure and tests can see exactly what is used).
"""

from __future__ import annotations

import asyncio
from collections.abc import AsyncIterator
from dataclasses import dataclass
from typing import Any, Protocol

import numpy as np
import numpy.typing as npt

from service.config import ActuatorConfig, BusSettings


class BoardSession(Protocol):
    """What an axis needs from its board."""

    async def upload_tables(self, codes: npt.NDArray[np.int16]) -> int:
        """Write the tables to the inactive bank (verified by CRC); return that bank."""
        ...

    async def activate_bank(self, bank: int) -> None: ...

    async def enable(self) -> None: ...

    async def disable(self) -> None: ...

    async def stop(self) -> None: ...

    async def estop(self) -> None: ...

    async def clear_fault(self) -> None: ...

    def set_step_frequency(self, frequency_hz: float) -> None: ...

    def telemetry(self) -> AsyncIterator[TelemetryChunk]: ...

    async def close(self) -> None: ...


@dataclass(frozen=True)
class TelemetryChunk:
    """One telemetry batch as the axis consumes it."""

    time_s: npt.NDArray[np.float64]
    alpha: npt.NDArray[np.float64]  # unwrapped [rad]
    counts: npt.NDArray[np.int64]
    lost: int  # samples missing just before this batch


class BusPool:
    """One python-can bus per (interface, channel), shared by the axes that use it."""

    def __init__(self) -> None:
        self._buses: dict[tuple[str, str], Any] = {}
        self._users: dict[tuple[str, str], int] = {}
        self._lock = asyncio.Lock()

    async def acquire(self, settings: BusSettings) -> Any:
        raise NotImplementedError  # filled in when drivers.bus lands

    async def release(self, settings: BusSettings) -> None:
        raise NotImplementedError


async def open_session(pool: BusPool, config: ActuatorConfig) -> BoardSession:
    """Open the board of ``config`` on its (shared) bus."""
    raise NotImplementedError
