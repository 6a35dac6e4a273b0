"""Run as a separate process: one lab PC — a simulated board on its own in-process
virtual bus and a daemon with its Zenoh surface, as the daemon TOML says.

Usage: python lab_daemon_proc.py DAEMON_TOML SEED
Prints {"ready": [actuators]} once the surface is up, then runs until SIGTERM/SIGINT
(the daemon's own signal handling) and shuts everything down.
"""

from __future__ import annotations

import asyncio
import json
import sys

import can

from piezo_ilc.service.config import load_config
from piezo_ilc.service.daemon import Daemon
from piezo_ilc.service.zenoh_api.server import attach
from piezo_ilc.sim_bus.board import SimulatedBoard


async def serve(config_path: str, seed: int) -> None:
    config = load_config(config_path)
    buses = []
    boards = []
    for axis in config.actuators:
        bus = can.Bus(interface="virtual", channel=axis.bus.channel)
        board = SimulatedBoard(bus, node_id=axis.node_id, fd=axis.fd, seed=seed)
        board.start()
        buses.append(bus)
        boards.append(board)
    daemon = Daemon(config)
    surface = None
    try:
        await daemon.start()
        surface = await attach(daemon, config.zenoh)
        print(json.dumps({"ready": sorted(daemon.axes)}), flush=True)
        await daemon.run_until_stopped()
    finally:
        if surface is not None:
            await surface.close()
        await daemon.stop()
        for board in boards:
            board.stop()
        for bus in buses:
            bus.shutdown()


if __name__ == "__main__":
    asyncio.run(serve(sys.argv[1], int(sys.argv[2])))
