"""The daemon's view of one board: a session over a python-can bus shared per channel.

Several axes on one physical bus share one ``drivers.bus.CanTransport`` (``BusPool``);
each axis holds one ``BoardSession`` (a ``drivers.client.BoardClient`` behind a narrow
protocol, so the axis's loop reads as the procedure and the tests see what is used).
"""

from __future__ import annotations

import asyncio
from typing import Any, Protocol, Self

import can
import numpy as np
import numpy.typing as npt

from piezo_ilc.drivers.bus import BusConfig, CanTransport
from piezo_ilc.drivers.client import BoardClient
from piezo_ilc.drivers.errors import BusError
from piezo_ilc.drivers.protocol.constants import TELEMETRY_CLASSIC_DECIMATION, FaultFlag
from piezo_ilc.drivers.stream import TelemetryBatch
from piezo_ilc.service.config import ActuatorConfig, BusSettings


class TelemetryStream(Protocol):
    """Telemetry batches from the moment of subscription; ``close`` ends it."""

    def __aiter__(self) -> Self: ...

    async def __anext__(self) -> TelemetryBatch: ...

    def close(self) -> None: ...


class BoardSession(Protocol):
    """What an axis needs from its board."""

    @property
    def telemetry_block_size(self) -> int:
        """Board samples per telemetry block, one sample sent per block (1 FD, 10 classic)."""
        ...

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

    def telemetry(self) -> TelemetryStream: ...

    def board_faults(self) -> list[str]:
        """Names of the fault bits the board's latest heartbeat reports as latched."""
        ...

    async def close(self) -> None: ...


def bus_config(settings: BusSettings) -> BusConfig:
    """The driver's bus configuration for these settings."""
    kwargs: dict[str, Any] = {
        "interface": settings.interface,
        "channel": settings.channel,
        "bitrate": settings.bitrate,
        "fd": settings.fd,
    }
    if settings.data_bitrate is not None:
        kwargs["data_bitrate"] = settings.data_bitrate
    if settings.log_path is not None:
        kwargs["log_path"] = settings.log_path
    return BusConfig(**kwargs)


def _open_transport(settings: BusSettings) -> CanTransport:
    config = bus_config(settings)
    if not settings.options:
        return CanTransport.open(config)
    # Extra back-end arguments (e.g. python-can-remote's): open the bus here, the
    # transport owns and closes it.
    try:
        kwargs: dict[str, Any] = {"interface": settings.interface, "channel": settings.channel}
        if settings.interface != "socketcan":
            kwargs["bitrate"] = settings.bitrate
        if settings.fd:
            kwargs["fd"] = True
        kwargs.update(settings.options)
        bus = can.Bus(**kwargs)
    except (can.CanError, OSError, ValueError, ImportError) as exc:
        raise BusError(f"cannot open {settings.interface}:{settings.channel}: {exc}") from exc
    try:
        return CanTransport(bus, log_path=settings.log_path, owns_bus=True)
    except BaseException:
        bus.shutdown()
        raise


class BusPool:
    """One transport per (interface, channel), shared by the axes that use it."""

    def __init__(self) -> None:
        self._transports: dict[tuple[str, str], CanTransport] = {}
        self._lock = asyncio.Lock()

    async def acquire(self, settings: BusSettings) -> CanTransport:
        """The transport of this bus, opened on first use (BusError when unreachable)."""
        async with self._lock:
            transport = self._transports.get(settings.key())
            if transport is None or transport.closed:
                transport = await asyncio.to_thread(_open_transport, settings)
                self._transports[settings.key()] = transport
            return transport

    async def close_all(self) -> None:
        """Close every transport (idempotent)."""
        async with self._lock:
            transports, self._transports = list(self._transports.values()), {}
        for transport in transports:
            await asyncio.to_thread(transport.close)


class ClientSession:
    """A connected ``BoardClient`` as a ``BoardSession``."""

    def __init__(self, client: BoardClient) -> None:
        self.client = client

    @property
    def telemetry_block_size(self) -> int:
        return 1 if self.client.fd else TELEMETRY_CLASSIC_DECIMATION

    async def upload_tables(self, codes: npt.NDArray[np.int16]) -> int:
        result = await self.client.upload_tables(codes)
        return int(result.bank)

    async def activate_bank(self, bank: int) -> None:
        await self.client.activate_bank(bank)

    async def enable(self) -> None:
        await self.client.enable()

    async def disable(self) -> None:
        await self.client.disable()

    async def stop(self) -> None:
        await self.client.stop()

    async def estop(self) -> None:
        await self.client.estop()

    async def clear_fault(self) -> None:
        await self.client.clear_fault()

    def set_step_frequency(self, frequency_hz: float) -> None:
        self.client.set_step_frequency(frequency_hz)

    def telemetry(self) -> TelemetryStream:
        return self.client.telemetry()

    def board_faults(self) -> list[str]:
        status = self.client.status
        if status is None:
            return []
        # POWER_ON only tells that the board (re)started; it is not a fault of the board.
        latched = status.fault_flags & ~FaultFlag.POWER_ON
        return [flag.name for flag in FaultFlag if flag and flag in latched and flag.name]

    async def close(self) -> None:
        await self.client.close()


async def open_session(pool: BusPool, config: ActuatorConfig) -> BoardSession:
    """Connect to the board of ``config`` on its shared bus (BoardTimeout if silent)."""
    transport = await pool.acquire(config.bus)
    client = BoardClient(transport, config.node_id, fd=config.fd)
    await client.connect()
    return ClientSession(client)
