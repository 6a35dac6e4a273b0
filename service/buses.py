"""The CAN buses of the daemon: one transport per physical bus, shared by its axes."""

from __future__ import annotations

import asyncio
import dataclasses

from piezo_ilc.drivers.bus import BusConfig, CanTransport
from piezo_ilc.service.config import BusSettings


def bus_config(settings: BusSettings) -> BusConfig:
    """The driver's bus configuration for these settings."""
    config = BusConfig(
        interface=settings.interface,
        channel=settings.channel,
        bitrate=settings.bitrate,
        fd=settings.fd,
        options=dict(settings.options),
        receive_buffer_bytes=settings.receive_buffer_bytes,
        log_path=settings.log_path,
        log_max_bytes=settings.log_max_bytes,
    )
    if settings.data_bitrate is not None:  # unset: the driver's default data phase
        config = dataclasses.replace(config, data_bitrate=settings.data_bitrate)
    return config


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
                transport = await asyncio.to_thread(CanTransport.open, bus_config(settings))
                self._transports[settings.key()] = transport
            return transport

    def opened(self, settings: BusSettings) -> CanTransport | None:
        """The open transport of this bus, or None (no await, no lock: the e-stop's path)."""
        transport = self._transports.get(settings.key())
        return None if transport is None or transport.closed else transport

    async def close_all(self) -> None:
        """Close every transport (idempotent)."""
        async with self._lock:
            transports, self._transports = list(self._transports.values()), {}
        for transport in transports:
            await asyncio.to_thread(transport.close)
