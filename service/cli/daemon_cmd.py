"""`piezo-ilc daemon --config FILE`: run the daemon in the foreground until SIGTERM/SIGINT.

Exit codes: 0 after a clean stop (with ``--check``: the configuration is valid), 1 when
the daemon failed after it was ready, 2 for a bad configuration (the daemon's TOML or the
Zenoh configuration it names: restarting cannot fix either), 3 when the daemon cannot
start (bus unreachable, ledger unusable, Zenoh endpoint in use). Logs go to stderr as
logfmt or JSON lines (``log_format``, :mod:`piezo_ilc.service.logs`).

Under systemd (``Type=notify``) the daemon tells the service manager ``READY=1`` once its
axes are loaded and the operator surface is up, and ``STOPPING=1`` when a stop begins
(:func:`sd_notify`; nothing is sent outside systemd).
"""

from __future__ import annotations

import argparse
import contextlib
import logging
import os
import signal
import socket
import sys
from collections.abc import Callable, Mapping
from pathlib import Path
from typing import TYPE_CHECKING, Any

if TYPE_CHECKING:
    from piezo_ilc.service.config import DaemonConfig
    from piezo_ilc.service.daemon import Daemon

EXIT_OK = 0
EXIT_FAILED = 1
EXIT_BAD_CONFIG = 2
EXIT_CANNOT_START = 3

log = logging.getLogger(__name__)


def sd_notify(state: str, environ: Mapping[str, str] | None = None) -> bool:
    """Send one sd_notify(3) message (``READY=1``, ``STOPPING=1``, ``STATUS=...``).

    The message is one datagram on the AF_UNIX socket named by ``$NOTIFY_SOCKET`` (a path,
    or ``@name`` in the abstract namespace). Returns False, having sent nothing, when the
    variable is unset (not started by systemd) or the socket cannot be reached; a failure
    is logged, never raised: the daemon runs the boards whether or not systemd listens.
    """
    address = (os.environ if environ is None else environ).get("NOTIFY_SOCKET", "")
    if not address:
        return False
    if address.startswith("@"):
        address = "\0" + address[1:]
    elif not address.startswith("/"):
        log.warning("unsupported NOTIFY_SOCKET address", extra={"notify_socket": address})
        return False
    try:
        with socket.socket(socket.AF_UNIX, socket.SOCK_DGRAM | socket.SOCK_CLOEXEC) as sock:
            sock.connect(address)
            sock.sendall(state.encode("utf-8"))
    except OSError as exc:
        log.warning(
            "cannot notify the service manager",
            extra={"notify_socket": address.replace("\0", "@"), "error": str(exc)},
        )
        return False
    return True


def register(subparsers: Any) -> None:
    parser = subparsers.add_parser(
        "daemon",
        help="run the controller daemon in the foreground",
        description="Run every configured actuator's campaign; stop with SIGTERM or Ctrl-C. "
        "Exit status: 0 clean stop, 1 failed while running, 2 bad configuration, 3 cannot "
        "start (bus, ledger, Zenoh endpoint).",
    )
    parser.add_argument(
        "--config",
        required=True,
        type=Path,
        metavar="FILE",
        help="daemon configuration file (TOML)",
    )
    parser.add_argument(
        "--no-zenoh",
        action="store_true",
        help="do not start the Zenoh operator surface (status and commands)",
    )
    parser.add_argument(
        "--check",
        action="store_true",
        help="only validate the configuration (and its Zenoh configuration file), print a "
        "summary, exit 0 if valid or 2 if not; opens no bus, ledger or network",
    )
    parser.set_defaults(handler=run)


class _BadZenohConfig(Exception):
    """The Zenoh configuration cannot be used (exit 2, not a restartable failure)."""


class _Progress:
    """How far the run got: an error before READY is 'cannot start', after it 'failed'."""

    ready = False


async def _attach_operator_surface(daemon: Daemon, config: DaemonConfig) -> Any:
    """The Zenoh publisher and queryables (service.zenoh_api)."""
    from piezo_ilc.service.errors import DaemonError
    from piezo_ilc.service.zenoh_api.errors import ZenohConfigError
    from piezo_ilc.service.zenoh_api.server import attach

    try:
        return await attach(daemon, config.zenoh)
    except ZenohConfigError as exc:
        raise _BadZenohConfig(str(exc)) from exc
    except (OSError, ValueError) as exc:  # endpoint in use, TLS files unreadable
        raise DaemonError(f"cannot start the Zenoh operator surface: {exc}") from exc


OnReady = Callable[["Daemon"], None]


async def _serve(
    config: DaemonConfig, with_zenoh: bool, progress: _Progress, on_ready: OnReady | None
) -> None:
    """Start, report ready, wait for SIGTERM/SIGINT, report stopping, stop."""
    import asyncio  # here, not at the top: the CLI's parser is built without asyncio

    from piezo_ilc.service.daemon import Daemon

    stop_requested = asyncio.Event()
    loop = asyncio.get_running_loop()
    installed: list[signal.Signals] = []
    for sig in (signal.SIGTERM, signal.SIGINT):
        with contextlib.suppress(NotImplementedError, RuntimeError, ValueError):
            loop.add_signal_handler(sig, stop_requested.set)
            installed.append(sig)
    daemon = Daemon(config)
    surface: Any = None
    try:
        await daemon.start()  # a signal meanwhile is kept: the wait below returns at once
        if with_zenoh:
            surface = await _attach_operator_surface(daemon, config)
        names = ", ".join(daemon.axes)
        progress.ready = True
        if on_ready is not None:
            on_ready(daemon)
        sd_notify(f"READY=1\nSTATUS=serving {len(daemon.axes)} actuator(s): {names}")
        log.info(
            "daemon ready",
            extra={
                "actuators": names,
                "zenoh": ",".join(config.zenoh.listen) if surface is not None else "off",
            },
        )
        await stop_requested.wait()
    finally:
        sd_notify("STOPPING=1\nSTATUS=stopping: halting the boards")
        try:
            await daemon.stop()
        finally:
            if surface is not None:
                try:
                    await surface.close()
                except Exception as exc:  # the boards are halted already; say so, go on
                    log.warning("closing the Zenoh surface failed", extra={"error": str(exc)})
            for sig in installed:
                loop.remove_signal_handler(sig)


def _check_zenoh(config: DaemonConfig) -> None:
    """Build the daemon's Zenoh configuration now, so a bad file fails before anything opens."""
    from piezo_ilc.service.zenoh_api.errors import ZenohConfigError
    from piezo_ilc.service.zenoh_api.session import SessionRole, zenoh_config

    try:
        zenoh_config(config.zenoh, SessionRole.DAEMON)
    except ZenohConfigError as exc:
        raise _BadZenohConfig(str(exc)) from exc


def _summary(config: DaemonConfig, with_zenoh: bool) -> str:
    lines = [f"configuration valid: {len(config.actuators)} actuator(s)"]
    for axis in config.actuators:
        lines.append(
            f"  {axis.name}: node {axis.node_id} on {axis.bus.interface}:{axis.bus.channel}"
            f"{' (FD)' if axis.fd else ''}, autostart {'on' if axis.autostart else 'off'}"
        )
    lines.append(f"  ledger: {config.ledger.path}")
    zenoh = f"listen {', '.join(config.zenoh.listen) or 'nowhere'}" if with_zenoh else "off"
    lines.append(f"  zenoh: {zenoh}")
    lines.append(f"  logs: {config.log_format} at {config.log_level}")
    return "\n".join(lines)


def run(args: argparse.Namespace) -> int:
    from piezo_ilc.service.config import ConfigError, load_config

    try:
        config = load_config(args.config)
        with_zenoh = config.zenoh_enabled and not args.no_zenoh
        if with_zenoh:
            _check_zenoh(config)
    except (ConfigError, _BadZenohConfig) as exc:
        print(f"piezo-ilc daemon: {exc}", file=sys.stderr)
        return EXIT_BAD_CONFIG
    if args.check:
        print(_summary(config, with_zenoh))
        return EXIT_OK
    return serve(config, with_zenoh)


def serve(config: DaemonConfig, with_zenoh: bool, on_ready: OnReady | None = None) -> int:
    """Run the daemon of ``config`` in the foreground until SIGTERM/SIGINT; the exit code.

    ``on_ready(daemon)`` runs once its axes are loaded and the operator surface is up
    (`piezo-ilc lab` prints what to try there). Logs as the configuration says.
    """
    import asyncio

    from piezo_ilc.drivers.errors import BoardError
    from piezo_ilc.service.errors import DaemonError, LedgerError
    from piezo_ilc.service.logs import configure_logging

    handler = configure_logging(config.log_level, config.log_format)
    progress = _Progress()
    try:
        asyncio.run(_serve(config, with_zenoh, progress, on_ready))
    except _BadZenohConfig as exc:
        log.error("bad Zenoh configuration", extra={"reason": str(exc)})
        return EXIT_BAD_CONFIG
    except (BoardError, DaemonError, LedgerError, OSError) as exc:
        if progress.ready:
            log.error("daemon failed", extra={"reason": str(exc)})
            return EXIT_FAILED
        log.error("cannot start", extra={"reason": str(exc)})
        return EXIT_CANNOT_START
    finally:
        logging.getLogger().removeHandler(handler)
    return EXIT_OK
