"""The CAN buses of the daemon: one transport per physical bus, shared by its axes."""

from __future__ import annotations

import asyncio
from typing import Any

import can

from piezo_ilc.drivers.bus import BusConfig, CanTransport
from piezo_ilc.drivers.errors import BusError
from piezo_ilc.service.config import BusSettings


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
