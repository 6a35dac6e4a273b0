"""E-stop first: the ESTOP frame on the bus, measured from the Zenoh query's arrival, with
thousands of `set` commands (each changing the learning gain) queued in front of it.

One process, all of it real: a daemon with a simulated board walking a campaign on a
virtual CAN bus, its Zenoh surface on loopback, a client that sends ``--sets`` `set`
queries without waiting and then one `estop`, and a listener on the same bus that stamps
the ESTOP frame when it appears. Printed (``time.perf_counter`` in this process):

- query arrival (the surface's Zenoh callback) -> ESTOP frame on the bus;
- the client's `get` -> ESTOP frame on the bus;
- how many `set` commands had run and how many still waited at that moment.

Run: ``.venv/bin/python benchmarks/bench_estop.py [--sets 3000] [--capacity N]`` (the
default lets every set queue; ``--capacity 32`` is the surface's default lane).
"""

from __future__ import annotations

import argparse
import asyncio
import sys
import tempfile
import threading
import time
from dataclasses import dataclass
from pathlib import Path

import can
import zenoh

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from piezo_ilc.drivers.protocol import codec
from piezo_ilc.drivers.protocol.constants import COMMAND_ID, BoardState, Command, frame_id
from piezo_ilc.service.api.models import AxisState, CommandReply, SetParams
from piezo_ilc.service.daemon import Daemon
from piezo_ilc.service.zenoh_api.client import URGENT_PRIORITY, OperatorClient
from piezo_ilc.service.zenoh_api.server import OperatorSurface
from piezo_ilc.service.zenoh_api.settings import ZenohSettings
from tests.conftest import free_tcp_port
from tests.rig import actuator, boards, daemon_config, wait_state

SETS = 3000
NODE = 1


@dataclass(frozen=True)
class EstopOnTheBus:
    sets: int
    capacity: int
    arrival_to_frame_s: float
    get_to_frame_s: float
    sets_done: int
    sets_waiting: int
    board_state: BoardState
    reply: CommandReply

    def lines(self) -> list[str]:
        return [
            f"e-stop behind {self.sets} queued `set` commands (each a gain change; lane "
            f"capacity {self.capacity}), real daemon and simulated board on a virtual bus:",
            f"  estop query arrival -> ESTOP frame on the bus: "
            f"{self.arrival_to_frame_s * 1e3:.2f} ms",
            f"  client estop get    -> ESTOP frame on the bus: {self.get_to_frame_s * 1e3:.2f} ms",
            f"  then: {self.sets_done} sets had run, {self.sets_waiting} still waited; "
            f"board {self.board_state.name}; reply ok={self.reply.ok} state={self.reply.state}",
        ]


class EstopStamp(can.Listener):
    """Stamps the first ESTOP command frame for the board."""

    def __init__(self) -> None:
        self.seen_s: float | None = None
        self.event = threading.Event()

    def on_message_received(self, msg: can.Message) -> None:
        if (self.seen_s is None and msg.arbitration_id == frame_id(COMMAND_ID, NODE)
                and codec.decode_command(bytes(msg.data)).command is Command.ESTOP):
            self.seen_s = time.perf_counter()
            self.event.set()


def _flood_then_estop(client: OperatorClient, sets: int) -> tuple[float, CommandReply]:
    session = client.session
    # Alternating gains: every set really changes it (a learner is rebuilt each time).
    bodies = [SetParams(learning_gain=g).model_dump_json().encode() for g in (1.0e8, 1.1e8)]
    handlers = [
        session.get(client.keys.command("x", "set"), payload=bodies[i % 2], timeout=600.0,
                    consolidation=zenoh.ConsolidationMode.NONE)
        for i in range(sets)
    ]
    get_s = time.perf_counter()
    replies = list(session.get(client.keys.command("x", "estop"), timeout=30.0,
                               priority=URGENT_PRIORITY, express=True))
    assert replies and replies[0].ok is not None, "no reply to estop"
    del handlers  # the rest of the sets are answered (or dropped at close) later
    return get_s, CommandReply.model_validate_json(replies[0].ok.payload.to_bytes())


async def measure(sets: int = SETS, capacity: int | None = None) -> EstopOnTheBus:
    port = free_tcp_port()
    lane = sets + 16 if capacity is None else capacity
    with tempfile.TemporaryDirectory() as tmp, boards(NODE) as (channel, (board,)):
        config = daemon_config(Path(tmp), [actuator(
            "x", channel, node_id=NODE, autostart=True,
            # back and forth: a campaign that stays inside the soft limits (±1 mm)
            campaign={"trials": 50, "step_frequencies_hz": [10.0, -10.0],
                      "cycles_per_trial": 100})],
            learning_worker="thread")
        listener_bus = can.Bus(interface="virtual", channel=channel)
        stamp = EstopStamp()
        notifier = can.Notifier(listener_bus, [stamp], timeout=0.01)
        daemon = Daemon(config)
        await daemon.start()
        surface = OperatorSurface(daemon.axes, ZenohSettings(listen=[f"tcp/127.0.0.1:{port}"]),
                                  command_queue_capacity=lane)
        try:
            await surface.start()
            await wait_state(daemon.axes["x"], AxisState.RUNNING)
            client = await asyncio.to_thread(
                OperatorClient, ZenohSettings(connect=[f"tcp/127.0.0.1:{port}"], listen=[]))
            try:
                get_s, reply = await asyncio.to_thread(_flood_then_estop, client, sets)
            finally:
                await asyncio.to_thread(client.close)
            await asyncio.to_thread(stamp.event.wait, 10.0)
            waiting = surface.commands_waiting("x")
            [dispatch] = list(surface.estop_dispatches)
        finally:
            await surface.close()
            await daemon.stop()
            notifier.stop()
            listener_bus.shutdown()
        assert stamp.seen_s is not None, "no ESTOP frame on the bus"
        return EstopOnTheBus(
            sets=sets,
            capacity=lane,
            arrival_to_frame_s=stamp.seen_s - dispatch.arrived_s,
            get_to_frame_s=stamp.seen_s - get_s,
            sets_done=max(0, sets - waiting),
            sets_waiting=waiting,
            board_state=board.state,
            reply=reply,
        )


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--sets", type=int, default=SETS, help="set commands sent first")
    parser.add_argument("--capacity", type=int, default=None,
                        help="the surface's command lane (default: every set queues)")
    parser.add_argument("--runs", type=int, default=3, help="repetitions")
    args = parser.parse_args()
    for _ in range(args.runs):
        figures = asyncio.run(measure(args.sets, args.capacity))
        print("\n".join(figures.lines()))


if __name__ == "__main__":
    main()
