"""`piezo-ilc lab`: a simulated lab that stays up: board(s), the daemon, Zenoh, a shared bus.

One process runs N simulated boards (node ids 1..N, actuators x, y, z, ...) on an
in-process python-can virtual channel, serves that channel to other processes on this
machine through python-can-remote bound to 127.0.0.1 (``ws://127.0.0.1:54701/``,
interface ``remote``: a second ``piezo-ilc sim``, a recorder, ``python -m can.logger``
can join), and runs the daemon (``daemon_cmd.serve``) with its Zenoh surface on the
default endpoint tcp/127.0.0.1:7447, multicast scouting off. Once it is up it prints what
to try from another terminal (`watch`, `status`, `move`, `estop`, `clear-fault`) and
stays up until SIGINT/SIGTERM (exit 0 after a clean stop). Exit 2: a bad option or
configuration, or an endpoint or bus port already taken; 3: the daemon cannot start.
"""

from __future__ import annotations

import argparse
import os
import shlex
import shutil
import sys
import tempfile
import uuid
from collections.abc import Iterator
from contextlib import ExitStack, contextmanager
from pathlib import Path
from typing import TYPE_CHECKING, Any

from piezo_ilc.drivers.protocol.constants import NODE_COUNT

if TYPE_CHECKING:
    from piezo_ilc.service.config import DaemonConfig
    from piezo_ilc.service.daemon import Daemon

READY_LINE = "piezo-ilc lab ready"
ACTUATOR_NAMES = ("x", "y", "z", "u", "v", "w")  # then a7, a8, ...
MAX_BOARDS = NODE_COUNT - 1  # boards take node ids 1..N of the protocol's 0..NODE_COUNT-1
EXIT_OK = 0
EXIT_USAGE = 2
ENTRY_MODULE = "piezo_ilc.service.cli.main"


def register(subparsers: Any) -> None:
    from piezo_ilc.service.cli.bus_server import DEFAULT_BUS_PORT

    text = "simulated board(s) + daemon + Zenoh on loopback, up until Ctrl-C"
    parser = subparsers.add_parser(
        "lab", help=text,
        description=f"{text}. Other processes join its CAN bus as python-can interface "
        f"remote, channel ws://127.0.0.1:PORT/ (default port {DEFAULT_BUS_PORT}); operator "
        "commands reach its daemon on the Zenoh endpoint without flags.",
    )
    parser.add_argument("--boards", type=int, default=1, metavar="N",
                        help="simulated boards, node ids 1..N, actuators x, y, z, ... "
                        "(default 1; with --config: one per configured actuator)")
    framing = parser.add_mutually_exclusive_group()
    framing.add_argument("--fd", dest="fd", action="store_const", const=True, default=None,
                         help="CAN FD boards (the default; with --config: each actuator's fd)")
    framing.add_argument("--classic", dest="fd", action="store_const", const=False,
                         help="classic CAN boards (8-byte frames, decimated telemetry)")
    parser.add_argument("--listen", action="append", default=None, metavar="ENDPOINT",
                        help="Zenoh endpoint the daemon serves (repeatable; default "
                        "tcp/127.0.0.1:7447, where the CLI looks without flags)")
    parser.add_argument("--connect", action="append", default=None, metavar="ENDPOINT",
                        help="Zenoh endpoint to connect to as well, e.g. a router "
                        "(repeatable; default none)")
    parser.add_argument("--bus-port", type=int, default=DEFAULT_BUS_PORT, metavar="PORT",
                        help="TCP port of the shared CAN bus on 127.0.0.1 (default "
                        "%(default)s; 0 picks a free one)")
    parser.add_argument("--ledger", type=Path, default=None, metavar="PATH",
                        help="ledger file (default: ledger.sqlite3 in a new temporary "
                        "directory, named at start)")
    parser.add_argument("--config", type=Path, default=None, metavar="DAEMON_TOML",
                        help="take actuators, campaigns, learning and limits from a daemon "
                        "configuration (its buses become the lab's, one board per actuator)")
    parser.add_argument("--seed", type=int, default=0, metavar="N",
                        help="noise seed of the first board (board k: N + k; default 0)")
    parser.set_defaults(handler=run)


def entry_point() -> list[str]:
    """How to run `piezo-ilc` from another terminal: the name when it is on PATH, else
    the full path of this entry point, else the interpreter with ``-m``."""
    if shutil.which("piezo-ilc") is not None:
        return ["piezo-ilc"]
    script = Path(sys.argv[0]).resolve() if sys.argv and sys.argv[0] else None
    if script is not None and script.name == "piezo-ilc" and os.access(script, os.X_OK):
        return [str(script)]
    return [sys.executable, "-m", ENTRY_MODULE]


def try_next(config: DaemonConfig) -> list[str]:
    """The commands to try next, ready to paste (with --connect off the default)."""
    from piezo_ilc.service.zenoh_api.endpoints import DEFAULT_ENDPOINT

    command = shlex.join(entry_point())
    listen = config.zenoh.listen
    connect = "" if not listen or listen[0] == DEFAULT_ENDPOINT else f" --connect {listen[0]}"
    first = config.actuators[0].name
    return [
        f"{command} watch{connect}",
        f"{command} status{connect}",
        f"{command} move {first} --to -20e-6{connect}",
        f"{command} estop {first}{connect}",
        f"{command} clear-fault {first}{connect}",
    ]


def actuator_name(index: int) -> str:
    return ACTUATOR_NAMES[index] if index < len(ACTUATOR_NAMES) else f"a{index + 1}"


def lab_config(args: argparse.Namespace, channel: str, ledger: Path) -> DaemonConfig:
    """The daemon configuration of the lab: --config's (or defaults), on the lab's bus."""
    from piezo_ilc.service.config import ConfigError, config_from_mapping
    from piezo_ilc.service.config_files import SettingsFileError, read_toml

    data: dict[str, Any] = {}
    source = "piezo-ilc lab (embedded)"
    if args.config is not None:
        try:
            data = read_toml(args.config, "configuration")
        except SettingsFileError as exc:
            raise ConfigError(str(exc)) from exc
        source = str(args.config)
    actuators = data.get("actuators") or [
        {"name": actuator_name(k), "node_id": k + 1} for k in range(args.boards)
    ]
    if not isinstance(actuators, list) or not all(isinstance(a, dict) for a in actuators):
        raise ConfigError(f"invalid configuration {source}: actuators must be a list of tables")
    for actuator in actuators:
        fd = args.fd if args.fd is not None else bool(actuator.get("fd", True))
        actuator["fd"] = fd
        actuator["bus"] = {"interface": "virtual", "channel": channel, "fd": fd}
    zenoh = dict(data.get("zenoh") or {})
    if args.listen:
        zenoh["listen"] = args.listen
    if args.connect:
        zenoh["connect"] = args.connect
    zenoh["multicast_scouting"] = False
    data.update(
        actuators=actuators,
        zenoh=zenoh,
        ledger={**(data.get("ledger") or {}), "path": str(ledger)},
        zenoh_enabled=True,
    )
    data.setdefault("status_period_s", 0.25)
    data.setdefault("log_level", "WARNING")
    return config_from_mapping(data, source=source)


@contextmanager
def simulated_boards(config: DaemonConfig, seed: int) -> Iterator[None]:
    """One started simulated board per actuator, on the actuator's (virtual) bus."""
    import can

    from piezo_ilc.sim_bus.board import SimulatedBoard

    with ExitStack() as stack:
        for k, axis in enumerate(config.actuators):
            bus = can.Bus(interface="virtual", channel=axis.bus.channel)
            stack.callback(bus.shutdown)
            board = SimulatedBoard(bus, node_id=axis.node_id, fd=axis.fd, seed=seed + k)
            board.start()
            stack.callback(board.stop)
        yield


def _fail(message: str, code: int = EXIT_USAGE) -> int:
    print(f"piezo-ilc lab: {message}", file=sys.stderr)
    return code


def _ready_lines(config: DaemonConfig, bus_url: str, ledger: Path) -> list[str]:
    boards = ", ".join(
        f"{a.name} (node {a.node_id}{', FD' if a.fd else ''})" for a in config.actuators
    )
    join = shlex.join([*entry_point(), "sim", "--interface", "remote", "--channel", bus_url,
                       "--node-id", str(len(config.actuators) + 1)])
    return [
        f"{READY_LINE}: {len(config.actuators)} simulated board(s) and the daemon are up",
        f"  actuators: {boards}",
        f"  Zenoh: {', '.join(config.zenoh.listen) or 'listens nowhere'}"
        + (f" (connects to {', '.join(config.zenoh.connect)})" if config.zenoh.connect else "")
        + ", multicast scouting off",
        f"  CAN bus: python-can interface remote, channel {bus_url} (127.0.0.1 only);",
        f"    another board joins it: {join}" + (" --fd" if config.actuators[0].fd else ""),
        f"  ledger: {ledger}",
        "try, in another terminal:",
        *(f"  {line}" for line in try_next(config)),
        "Ctrl-C (or SIGTERM) stops the lab.",
    ]


def run(args: argparse.Namespace) -> int:
    from piezo_ilc.service.cli.bus_server import LoopbackBusServer
    from piezo_ilc.service.cli.daemon_cmd import serve
    from piezo_ilc.service.cli.demo_cmd import endpoint_in_use
    from piezo_ilc.service.config import ConfigError

    if not 1 <= args.boards <= MAX_BOARDS:
        return _fail(f"--boards {args.boards} is outside [1, {MAX_BOARDS}]")
    channel = f"piezo-lab-{uuid.uuid4().hex[:8]}"
    ledger: Path = args.ledger or Path(tempfile.mkdtemp(prefix="piezo-lab-")) / "ledger.sqlite3"
    try:
        config = lab_config(args, channel, ledger)
    except ConfigError as exc:
        return _fail(str(exc))
    taken = [e for e in config.zenoh.listen if endpoint_in_use(e)]
    if taken:
        return _fail(f"{taken[0]} is already in use (another lab, demo or daemon?); stop it, "
                     "or serve elsewhere: piezo-ilc lab --listen tcp/127.0.0.1:7448")
    try:
        bus_server = LoopbackBusServer(channel, args.bus_port)
    except OSError as exc:
        return _fail(f"cannot serve the CAN bus on 127.0.0.1:{args.bus_port}: {exc} "
                     "(another lab? choose one: --bus-port 0 picks a free port)")

    def on_ready(_daemon: Daemon) -> None:
        print("\n".join(_ready_lines(config, bus_server.url, ledger)), flush=True)

    with bus_server, simulated_boards(config, args.seed):
        code = serve(config, with_zenoh=True, on_ready=on_ready)
    if code == EXIT_OK:
        print(f"piezo-ilc lab stopped; the ledger stays at {ledger}", flush=True)
    return code
