"""The daemon: all axes, the shared ledger and buses, observers, signals, status ticks.

Lifecycle: ``await start()`` opens the ledger and the buses (an unreachable bus fails
here, so the CLI can exit non-zero), loads every axis's last committed state and starts
the campaigns of axes with ``autostart``; ``await stop()`` (idempotent) stops every axis
cleanly, closes the sessions, buses and ledger. ``run_until_stopped()`` installs SIGTERM
and SIGINT handlers and returns once the daemon has stopped.
"""

from __future__ import annotations

import asyncio
import contextlib
import functools
import gc
import logging
import signal
from collections.abc import Mapping
from enum import StrEnum
from types import MappingProxyType

from piezo_ilc.service.axis import Axis
from piezo_ilc.service.axis.board import BoardSession, open_session, send_sessionless_estop
from piezo_ilc.service.axis.tasks import cancel_and_wait, spawn
from piezo_ilc.service.buses import BusPool
from piezo_ilc.service.config import ActuatorConfig, DaemonConfig
from piezo_ilc.service.errors import CommandRejected, DaemonError, LedgerError, StartupError
from piezo_ilc.service.learning import LearningError
from piezo_ilc.service.learning_worker import LearningWorker
from piezo_ilc.service.ledger import Ledger
from piezo_ilc.service.observer import DaemonObserver, ObserverFanout

log = logging.getLogger(__name__)


class DaemonState(StrEnum):
    CREATED = "created"
    STARTING = "starting"
    RUNNING = "running"
    STOPPING = "stopping"
    STOPPED = "stopped"


class Daemon:
    """Drives every configured actuator concurrently, each with its own learning state."""

    def __init__(self, config: DaemonConfig) -> None:
        self.config = config
        self.state = DaemonState.CREATED
        self._fanout = ObserverFanout()
        self._pool = BusPool()
        self._ledger: Ledger | None = None
        self._worker = LearningWorker(
            config.learning_worker,
            max_workers=min(len(config.actuators), config.learning_processes),
        )
        self._axes: dict[str, Axis] = {}
        self._status_task: asyncio.Task[None] | None = None
        self._stopped = asyncio.Event()
        self._stop_task: asyncio.Task[None] | None = None

    @property
    def axes(self) -> Mapping[str, Axis]:
        return MappingProxyType(self._axes)

    @property
    def ledger(self) -> Ledger:
        if self._ledger is None:
            raise DaemonError("the daemon is not started")
        return self._ledger

    def add_observer(self, observer: DaemonObserver) -> None:
        """Receive status, trial, waveform and telemetry payloads (on the event loop)."""
        self._fanout.add(observer)

    def remove_observer(self, observer: DaemonObserver) -> None:
        self._fanout.remove(observer)

    async def _open_session(self, actuator: ActuatorConfig) -> BoardSession:
        return await open_session(self._pool, actuator)

    def _send_estop(self, actuator: ActuatorConfig) -> None:
        send_sessionless_estop(self._pool, actuator)

    async def start(self) -> None:
        """Open ledger and buses, load every axis, start autostart campaigns."""
        if self.state is not DaemonState.CREATED:
            raise DaemonError(f"start() called on a daemon that is {self.state.value}")
        self.state = DaemonState.STARTING
        try:
            settings = self.config.ledger
            self._ledger = await asyncio.to_thread(
                functools.partial(
                    Ledger, settings.path, settings.raw_sample_retention_trials,
                    trial_retention=settings.trial_retention,
                    state_retention=settings.state_retention,
                )
            )
            for actuator in self.config.actuators:
                await self._pool.acquire(actuator.bus)
            await self._worker.start()  # children import the learning core meanwhile
            for actuator in self.config.actuators:
                axis = Axis(
                    actuator,
                    self._ledger,
                    self._open_session,
                    self._fanout,
                    telemetry_decimation=self.config.telemetry_decimation,
                    worker=self._worker,
                    send_estop=self._send_estop,
                )
                try:
                    await axis.load()
                except (LearningError, LedgerError) as exc:
                    raise StartupError(f"axis {actuator.name}: {exc}") from exc
                self._axes[actuator.name] = axis
        except BaseException:
            await self._close_resources()
            self.state = DaemonState.STOPPED
            self._stopped.set()
            raise
        self.state = DaemonState.RUNNING
        # What start-up allocated (modules, learners, configuration) is kept for good: out
        # of the collector's sight, a full collection pauses the loop for milliseconds, not
        # the hundreds that starve a board's 100 ms set-point watchdog (measured in tests/bus).
        gc.freeze()
        self._status_task = spawn(self._publish_status(), "daemon-status",
                                  "the daemon's periodic status")
        for actuator in self.config.actuators:
            if actuator.autostart:
                try:
                    await self._axes[actuator.name].start()
                except CommandRejected as exc:
                    log.warning(
                        "autostart refused", extra={"axis": actuator.name, "reason": exc.reason}
                    )
        log.info(
            "daemon started",
            extra={"axes": ",".join(self._axes), "ledger": str(self.config.ledger.path)},
        )

    async def _publish_status(self) -> None:
        period = self.config.status_period_s
        while True:
            for axis in self._axes.values():
                self._fanout.on_status(axis.status())
            await asyncio.sleep(period)

    async def stop(self) -> None:
        """Stop every axis, close sessions, buses and the ledger (idempotent)."""
        if self.state in (DaemonState.STOPPED, DaemonState.CREATED):
            self.state = DaemonState.STOPPED
            self._stopped.set()
            return
        if self.state is DaemonState.STOPPING:
            await self._stopped.wait()
            return
        self.state = DaemonState.STOPPING
        try:
            await asyncio.gather(*(axis.shutdown() for axis in self._axes.values()))
        finally:
            await self._close_resources()
            self.state = DaemonState.STOPPED
            self._stopped.set()
            log.info("daemon stopped")

    async def _close_resources(self) -> None:
        task, self._status_task = self._status_task, None
        await cancel_and_wait(task, "the daemon's periodic status")  # a failure is logged
        await self._pool.close_all()
        await self._worker.close()
        if self._ledger is not None:
            await asyncio.to_thread(self._ledger.close)

    def request_stop(self) -> None:
        """Ask for a clean stop from a signal handler (the stop runs as an owned task)."""
        if self._stop_task is None and self.state is DaemonState.RUNNING:
            self._stop_task = spawn(self.stop(), "daemon-stop", "the daemon's stop on a signal")

    async def run_until_stopped(self) -> None:
        """Start if needed, then wait for SIGTERM/SIGINT or ``stop()``; clean up."""
        if self.state is DaemonState.CREATED:
            await self.start()
        loop = asyncio.get_running_loop()
        installed: list[signal.Signals] = []
        for sig in (signal.SIGTERM, signal.SIGINT):
            with contextlib.suppress(NotImplementedError, RuntimeError, ValueError):
                loop.add_signal_handler(sig, self.request_stop)
                installed.append(sig)
        try:
            await self._stopped.wait()
            if self._stop_task is not None:
                await self._stop_task
        finally:
            for sig in installed:
                loop.remove_signal_handler(sig)
            await self.stop()
