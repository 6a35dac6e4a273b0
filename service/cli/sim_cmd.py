"""`piezo-ilc sim`: run a simulated board on a CAN bus until interrupted.

Examples: a board on SocketCAN, or a board that serves its own loopback-only bus
(python-can-remote on 127.0.0.1) which a daemon joins as ``interface = "remote"``,
``channel = "ws://127.0.0.1:54701/"`` (docs/operator.md, "Two processes")::

    piezo-ilc sim --interface socketcan --channel vcan0 --node-id 1 --fd
    piezo-ilc sim --serve-bus 54701 --node-id 1 --fd

Prints one ready line on stdout once the board answers (``sim board ready: ...``) and a
summary when it stops; log records (python-can's warnings, ...) go to stderr as logfmt
or JSON lines. Exit status: 0 after a stop, 2 bad arguments or actuator, 3 bus unusable.
"""

from __future__ import annotations

import argparse
import logging
import signal
import sys
import threading
import uuid
from types import FrameType

from piezo_ilc.drivers.protocol.constants import NODE_COUNT

READY_LINE = "sim board ready"
EXIT_OK = 0
EXIT_USAGE = 2
EXIT_BUS_UNUSABLE = 3
MAX_PORT = 65_535

log = logging.getLogger(__name__)


def register(subparsers: argparse._SubParsersAction[argparse.ArgumentParser]) -> None:
    parser = subparsers.add_parser(
        "sim", help="run a simulated board on a CAN bus",
        description="Simulated piezo amplifier board (protocol of drivers/protocol) with "
        "the physics plant, real-time paced, until Ctrl-C / SIGTERM.",
    )
    parser.add_argument("--interface", metavar="NAME",
                        help="python-can interface (socketcan, remote, ...); with --channel")
    parser.add_argument("--channel", metavar="CHANNEL",
                        help="channel of that interface (vcan0, ws://127.0.0.1:PORT/, ...)")
    parser.add_argument("--serve-bus", type=int, default=None, metavar="PORT",
                        help="instead of --interface/--channel: serve a new bus on "
                        "127.0.0.1:PORT (python-can-remote; others join it with interface "
                        "remote, channel ws://127.0.0.1:PORT/; 0 picks a free port)")
    parser.add_argument("--node-id", type=int, default=1, metavar="N",
                        help=f"board node id, 0..{NODE_COUNT - 1} (default: %(default)s)")
    parser.add_argument("--fd", action="store_true", help="CAN FD framing (64-byte frames)")
    parser.add_argument("--bitrate", type=int, default=1_000_000, metavar="BIT_PER_S",
                        help="nominal bit rate (default: %(default)s)")
    parser.add_argument("--data-bitrate", type=int, default=5_000_000, metavar="BIT_PER_S",
                        help="CAN FD data-phase bit rate (default: %(default)s)")
    parser.add_argument("--actuator", default="default", metavar="NAME_OR_FILE",
                        help='shipped actuator name or TOML path for the plant, or "ideal" '
                        "for the table-following plant (default: %(default)s)")
    parser.add_argument("--seed", type=int, default=0, metavar="N",
                        help="random seed of the plant's noise (default: %(default)s)")
    parser.add_argument("--watchdog-ms", type=float, default=100.0, metavar="MS",
                        help="set-point watchdog (default: %(default)s ms)")
    parser.add_argument("--duration", type=float, default=None, metavar="SECONDS",
                        help="stop after this many seconds (default: run until interrupted)")
    parser.add_argument("--log-level", default="WARNING", metavar="LEVEL",
                        choices=("DEBUG", "INFO", "WARNING", "ERROR"),
                        help="DEBUG, INFO, WARNING or ERROR (default: %(default)s)")
    parser.add_argument("--log-format", default="logfmt", metavar="FORMAT",
                        choices=("logfmt", "json"),
                        help="logfmt or json log lines on stderr (default: %(default)s)")
    parser.set_defaults(handler=run_sim)


def _fail(message: str, code: int) -> int:
    print(f"piezo-ilc sim: {message}", file=sys.stderr)
    return code


def run_sim(args: argparse.Namespace) -> int:
    from piezo_ilc.service.logs import configure_logging
    from piezo_ilc.sim_bus.board_plant import TableFollowingPlant

    if not 0 <= args.node_id < NODE_COUNT:
        return _fail(f"--node-id {args.node_id} is outside the protocol's node range "
                     f"0..{NODE_COUNT - 1}", EXIT_USAGE)
    partial_bus = (args.interface is None) != (args.channel is None)
    bus_given = args.interface is not None and args.channel is not None
    if partial_bus or bus_given == (args.serve_bus is not None):
        return _fail("give --interface and --channel, or --serve-bus PORT", EXIT_USAGE)
    if args.serve_bus is not None and not 0 <= args.serve_bus <= MAX_PORT:
        return _fail(f"--serve-bus {args.serve_bus} is outside [0, {MAX_PORT}]", EXIT_USAGE)
    if args.watchdog_ms <= 0 or (args.duration is not None and args.duration < 0):
        return _fail("--watchdog-ms must be > 0 and --duration >= 0", EXIT_USAGE)
    plant: object
    if args.actuator == "ideal":
        plant = lambda _seed: TableFollowingPlant()  # noqa: E731
    else:
        try:
            from piezo_ilc.sim_bus.plant import load_actuator

            plant = load_actuator(args.actuator)
        except (ImportError, ValueError, OSError) as exc:
            return _fail(f"actuator {args.actuator!r}: {exc}", EXIT_USAGE)
    handler = configure_logging(args.log_level, args.log_format)
    try:
        return _run_board(args, plant)
    finally:
        logging.getLogger().removeHandler(handler)


def _run_board(args: argparse.Namespace, plant: object) -> int:
    from piezo_ilc.service.cli.bus_server import LoopbackBusServer

    if args.serve_bus is None:
        return _run_board_on(args, plant, args.interface, args.channel)
    try:
        server = LoopbackBusServer(f"sim-bus-{uuid.uuid4().hex[:8]}", args.serve_bus)
    except OSError as exc:  # the port is taken
        return _fail(f"cannot serve a bus on 127.0.0.1:{args.serve_bus}: {exc}",
                     EXIT_BUS_UNUSABLE)
    with server:
        print(f"sim bus served: interface remote, channel {server.url} (127.0.0.1 only)",
              flush=True)
        return _run_board_on(args, plant, "virtual", server.channel)


def _run_board_on(args: argparse.Namespace, plant: object, interface: str, channel: str) -> int:
    from piezo_ilc.drivers.bus import BusConfig, open_bus
    from piezo_ilc.drivers.errors import BoardError
    from piezo_ilc.sim_bus.board import SimulatedBoard

    try:
        config = BusConfig(interface=interface, channel=channel,
                           bitrate=args.bitrate, fd=args.fd, data_bitrate=args.data_bitrate)
        bus = open_bus(config)
    except BoardError as exc:
        return _fail(f"cannot open the bus: {exc}", EXIT_BUS_UNUSABLE)
    done = threading.Event()

    def on_signal(_signum: int, _frame: FrameType | None) -> None:
        done.set()

    previous = signal.signal(signal.SIGTERM, on_signal)
    board = SimulatedBoard(bus, args.node_id, plant, seed=args.seed, fd=args.fd,
                           watchdog_s=args.watchdog_ms / 1000.0)
    try:
        board.start()
        print(f"{READY_LINE}: node {args.node_id} on {interface}:{channel}"
              f"{' (FD)' if args.fd else ''}", flush=True)
        log.info("sim board ready", extra={"node_id": args.node_id,
                                           "bus": f"{interface}:{channel}",
                                           "fd": args.fd})
        done.wait(args.duration)
    except KeyboardInterrupt:
        pass
    finally:
        board.stop()
        bus.shutdown()
        signal.signal(signal.SIGTERM, previous)
    print(f"sim board stopped: {board.frames_sent} frames sent, "
          f"{board.malformed_frames} malformed received", flush=True)
    log.info("sim board stopped", extra={"frames_sent": board.frames_sent,
                                         "malformed_frames": board.malformed_frames})
    return EXIT_OK
