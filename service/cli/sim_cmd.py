"""`piezo-ilc sim`: run a simulated board on a CAN bus until interrupted.

Example (two terminals, one virtual bus shared through python-can-remote, or vcan0)::

    piezo-ilc sim --interface socketcan --channel vcan0 --node-id 1 --fd
"""

from __future__ import annotations

import argparse
import signal
import sys
import threading
from types import FrameType

READY_LINE = "sim board ready"


def register(subparsers: argparse._SubParsersAction[argparse.ArgumentParser]) -> None:
    parser = subparsers.add_parser(
        "sim", help="run a simulated board on a CAN bus",
        description="Simulated piezo amplifier board (protocol of drivers/protocol) with "
        "the physics plant, real-time paced, until Ctrl-C / SIGTERM.",
    )
    parser.add_argument("--interface", required=True,
                        help="python-can interface name (virtual, socketcan, remote, ...)")
    parser.add_argument("--channel", required=True, help="channel of that interface")
    parser.add_argument("--node-id", type=int, default=1, help="board node id 0..15")
    parser.add_argument("--fd", action="store_true", help="CAN FD framing (64-byte frames)")
    parser.add_argument("--bitrate", type=int, default=1_000_000)
    parser.add_argument("--data-bitrate", type=int, default=5_000_000)
    parser.add_argument("--actuator", default="default",
                        help='actuator name or TOML path for the plant, or "ideal" for the '
                        "table-following plant")
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--watchdog-ms", type=float, default=100.0,
                        help="set-point watchdog [ms]")
    parser.add_argument("--duration", type=float, default=None,
                        help="stop after this many seconds (default: run until interrupted)")
    parser.set_defaults(handler=run_sim)


def run_sim(args: argparse.Namespace) -> int:
    from piezo_ilc.drivers.bus import BusConfig, open_bus
    from piezo_ilc.drivers.errors import BoardError
    from piezo_ilc.sim_bus.board import SimulatedBoard
    from piezo_ilc.sim_bus.board_plant import TableFollowingPlant

    if not 0 <= args.node_id <= 15:
        print(f"error: --node-id {args.node_id} outside 0..15", file=sys.stderr)
        return 2
    plant: object
    if args.actuator == "ideal":
        plant = lambda _seed: TableFollowingPlant()  # noqa: E731
    else:
        try:
            from piezo_ilc.sim_bus.plant import load_actuator

            plant = load_actuator(args.actuator)
        except (ImportError, ValueError, OSError) as exc:
            print(f"error: actuator {args.actuator!r}: {exc}", file=sys.stderr)
            return 2
    try:
        config = BusConfig(interface=args.interface, channel=args.channel,
                           bitrate=args.bitrate, fd=args.fd, data_bitrate=args.data_bitrate)
        bus = open_bus(config)
    except BoardError as exc:
        print(f"error: {exc}", file=sys.stderr)
        return 1
    done = threading.Event()

    def on_signal(_signum: int, _frame: FrameType | None) -> None:
        done.set()

    previous = signal.signal(signal.SIGTERM, on_signal)
    board = SimulatedBoard(bus, args.node_id, plant, seed=args.seed, fd=args.fd,
                           watchdog_s=args.watchdog_ms / 1000.0)
    try:
        board.start()
        print(f"{READY_LINE}: node {args.node_id} on {args.interface}:{args.channel}"
              f"{' (FD)' if args.fd else ''}", flush=True)
        done.wait(args.duration)
    except KeyboardInterrupt:
        pass
    finally:
        board.stop()
        bus.shutdown()
        signal.signal(signal.SIGTERM, previous)
    print(f"sim board stopped: {board.frames_sent} frames sent, "
          f"{board.malformed_frames} malformed received", flush=True)
    return 0
