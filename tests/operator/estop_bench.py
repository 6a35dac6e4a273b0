"""E-stop dispatch with thousands of `set` commands queued in front of it.

One process: an operator surface on loopback over an axis double whose ``set_params``
blocks the event loop for ``set_cost_s`` (as a learner rebuild on the loop does today),
and a client that sends ``SETS`` `set` queries without waiting, then one `estop`.
Figures (all from ``time.perf_counter`` in this process):

- dispatch: the estop query's arrival in the Zenoh callback -> ``axis.estop()`` called;
- end to end: the client's estop ``get`` -> ``axis.estop()`` called (includes Zenoh and
  the callbacks of every `set` that arrived before it);
- how many `set` commands had run, and how many were still waiting, at that moment.

The lead extends this to the ESTOP frame on the bus (target <= 20 ms).
Run: ``python -m tests.operator.estop_bench [--sets N] [--set-cost-ms MS] [--capacity N]``.
"""

from __future__ import annotations

import argparse
import asyncio
import time
from dataclasses import dataclass

import zenoh

from piezo_ilc.service.api.models import CommandReply, SetParams
from piezo_ilc.service.zenoh_api.client import URGENT_PRIORITY, OperatorClient
from piezo_ilc.service.zenoh_api.server import OperatorSurface
from piezo_ilc.service.zenoh_api.settings import ZenohSettings
from tests.conftest import free_tcp_port
from tests.operator.fake_axis import FakeAxis

SETS = 3000
SET_COST_S = 0.005  # a gain change rebuilt the learner on the loop: ~4.7 ms each (issue 13)
ACTUATOR = "x"


class TimedAxis(FakeAxis):
    """The fake axis, with a `set` that holds the loop and an e-stop that is timed."""

    def __init__(self, name: str, set_cost_s: float) -> None:
        super().__init__(name)
        self.set_cost_s = set_cost_s
        self.sets_done = 0
        self.estop_called_s: float | None = None
        self.sets_done_at_estop: int | None = None
        self.surface: OperatorSurface | None = None
        self.waiting_at_estop: int | None = None

    async def set_params(self, params: SetParams) -> None:
        # Blocking on purpose: the loop is held, as by numpy work (which frees the GIL).
        time.sleep(self.set_cost_s)  # noqa: ASYNC251
        self.sets_done += 1
        await super().set_params(params)

    async def estop(self) -> None:
        self.estop_called_s = time.perf_counter()
        self.sets_done_at_estop = self.sets_done
        if self.surface is not None:
            self.waiting_at_estop = self.surface.commands_waiting(self.name)
        await super().estop()


@dataclass(frozen=True)
class EstopFigures:
    sets_sent: int
    capacity: int
    set_cost_s: float
    send_s: float  # time to send every set query
    dispatch_s: float  # estop query arrival -> axis.estop()
    end_to_end_s: float  # client estop get -> axis.estop()
    sets_done_at_estop: int
    waiting_at_estop: int
    refused: int  # set replies that were 'lane full' refusals
    estop_reply: CommandReply

    def lines(self) -> list[str]:
        return [
            f"e-stop with {self.sets_sent} `set` commands sent first "
            f"(lane capacity {self.capacity}, each set holds the loop "
            f"{self.set_cost_s * 1e3:.1f} ms; sending them took {self.send_s * 1e3:.0f} ms)",
            f"  estop query arrival -> axis.estop() called: {self.dispatch_s * 1e3:.2f} ms",
            f"  client estop get    -> axis.estop() called: {self.end_to_end_s * 1e3:.2f} ms",
            f"  at that moment: {self.sets_done_at_estop} sets had run, "
            f"{self.waiting_at_estop} were still waiting in the lane; "
            f"{self.refused} sets were refused as 'lane full'",
            f"  estop reply: ok={self.estop_reply.ok} state={self.estop_reply.state}",
        ]


def _count_refusals(handlers: list[zenoh.Handler[zenoh.Reply]], wait: bool) -> int:
    """Count the set replies that are 'lane full' refusals: those already received, or
    (``wait``) every one, waiting for each query to end."""
    refused = 0
    for handler in handlers:
        replies = list(handler) if wait else [handler.try_recv()]
        for reply in replies:
            if reply is None or reply.ok is None:
                continue
            answer = CommandReply.model_validate_json(reply.ok.payload.to_bytes())
            if not answer.ok and "already waiting" in (answer.reason or ""):
                refused += 1
    return refused


def _flood_then_estop(
    client: OperatorClient, sets: int, wait_for_all: bool
) -> tuple[float, float, CommandReply, int]:
    session = client.session
    body = SetParams(learning_gain=1.0e8).model_dump_json().encode()
    began = time.perf_counter()
    handlers = [
        session.get(
            client.keys.command(ACTUATOR, "set"),
            payload=body,
            timeout=120.0,
            consolidation=zenoh.ConsolidationMode.NONE,
        )
        for _ in range(sets)
    ]
    sent = time.perf_counter()
    estop_sent = time.perf_counter()
    # As OperatorClient.command sends it: real-time priority, unbatched.
    replies = list(
        session.get(
            client.keys.command(ACTUATOR, "estop"),
            timeout=30.0,
            priority=URGENT_PRIORITY,
            express=True,
        )
    )
    assert replies and replies[0].ok is not None, "no reply to estop"
    reply = CommandReply.model_validate_json(replies[0].ok.payload.to_bytes())
    return sent - began, estop_sent, reply, _count_refusals(handlers, wait_for_all)


async def measure(
    sets: int = SETS, set_cost_s: float = SET_COST_S, capacity: int | None = None
) -> EstopFigures:
    """One run; ``capacity`` None queues every set (the lane is made large enough)."""
    port = free_tcp_port()
    axis = TimedAxis(ACTUATOR, set_cost_s)
    lane = sets + 16 if capacity is None else capacity
    surface = OperatorSurface(
        {ACTUATOR: axis},
        ZenohSettings(listen=[f"tcp/127.0.0.1:{port}"]),
        command_queue_capacity=lane,
    )
    axis.surface = surface
    await surface.start()
    try:
        client = await asyncio.to_thread(
            OperatorClient, ZenohSettings(connect=[f"tcp/127.0.0.1:{port}"], listen=[])
        )
        try:
            # With a bounded lane every set is answered soon (run or refused): count them
            # all; with every set queued, only what has arrived (the rest would take s).
            send_s, estop_sent, reply, refused = await asyncio.to_thread(
                _flood_then_estop, client, sets, capacity is not None
            )
        finally:
            await asyncio.to_thread(client.close)
        [dispatch] = list(surface.estop_dispatches)
    finally:
        await surface.close()
    assert axis.estop_called_s is not None and axis.sets_done_at_estop is not None
    return EstopFigures(
        sets_sent=sets,
        capacity=lane,
        set_cost_s=set_cost_s,
        send_s=send_s,
        dispatch_s=dispatch.delay_s,
        end_to_end_s=axis.estop_called_s - estop_sent,
        sets_done_at_estop=axis.sets_done_at_estop,
        waiting_at_estop=axis.waiting_at_estop or 0,
        refused=refused,
        estop_reply=reply,
    )


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--sets", type=int, default=SETS, help="set commands sent before")
    parser.add_argument(
        "--set-cost-ms", type=float, default=SET_COST_S * 1e3, help="loop time each set holds"
    )
    parser.add_argument(
        "--capacity", type=int, default=None, help="lane capacity (default: all sets queue)"
    )
    args = parser.parse_args()
    figures = asyncio.run(measure(args.sets, args.set_cost_ms / 1e3, args.capacity))
    print("\n".join(figures.lines()))


if __name__ == "__main__":
    main()
