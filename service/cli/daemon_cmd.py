"""`piezo-ilc daemon --config FILE`: run the daemon in the foreground until SIGTERM/SIGINT.

Exit codes: 0 after a clean stop, 2 for a bad configuration, 3 when the daemon cannot
start (bus unreachable, ledger unusable). Logs go to stderr as ``key=value`` lines.
"""

from __future__ import annotations

import argparse
import logging
import sys
from typing import Any

from piezo_ilc.service.logs import configure_logging

EXIT_OK = 0
EXIT_BAD_CONFIG = 2
EXIT_CANNOT_START = 3




def register(subparsers: Any) -> None:
    parser = subparsers.add_parser(
        "daemon",
        help="run the controller daemon in the foreground",
        description="Run every configured actuator's campaign; stop with SIGTERM or Ctrl-C.",
    )
    parser.add_argument("--config", required=True, help="daemon configuration (TOML)")
    parser.add_argument(
        "--no-zenoh", action="store_true", help="do not start the Zenoh operator surface"
    )
    parser.set_defaults(handler=run)


async def _serve(config: Any, with_zenoh: bool) -> None:
    import contextlib

    from piezo_ilc.service.daemon import Daemon

    daemon = Daemon(config)
    await daemon.start()
    surface: Any = None
    try:
        if with_zenoh and config.zenoh_enabled:
            surface = await _attach_operator_surface(daemon, config)
        await daemon.run_until_stopped()
    finally:
        if surface is not None:
            with contextlib.suppress(Exception):
                await surface.close()
        await daemon.stop()


async def _attach_operator_surface(daemon: Any, config: Any) -> Any:
    """The Zenoh publisher and queryables (service.zenoh_api), when installed."""
    import importlib

    log = logging.getLogger("piezo_ilc.daemon")
    try:
        module = importlib.import_module("piezo_ilc.service.zenoh_api.server")
    except ImportError:
        log.warning("zenoh operator surface not available (service.zenoh_api.server)")
        return None
    from piezo_ilc.service.errors import DaemonError

    try:
        return await module.attach(daemon, config.zenoh)
    except (OSError, ValueError) as exc:  # endpoint in use, bad Zenoh configuration
        raise DaemonError(f"cannot start the Zenoh operator surface: {exc}") from exc


def run(args: argparse.Namespace) -> int:
    import asyncio

    from piezo_ilc.drivers.errors import BoardError
    from piezo_ilc.service.config import ConfigError, load_config
    from piezo_ilc.service.errors import DaemonError, LedgerError

    try:
        config = load_config(args.config)
    except ConfigError as exc:
        print(f"piezo-ilc daemon: {exc}", file=sys.stderr)
        return EXIT_BAD_CONFIG
    configure_logging(config.log_level)
    try:
        asyncio.run(_serve(config, with_zenoh=not args.no_zenoh))
    except (BoardError, DaemonError, LedgerError, OSError) as exc:
        print(f"piezo-ilc daemon: cannot start: {exc}", file=sys.stderr)
        return EXIT_CANNOT_START
    return EXIT_OK
