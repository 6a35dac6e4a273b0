"""Red team: the e-stop reaches the board whether or not the daemon holds a session, and the
axis refuses motion from the moment the e-stop arrives (not from the board's next
heartbeat), until the operator's clear_fault.

Judged from the bus: a listener on the virtual channel stamps every ESTOP COMMAND frame it
sees; the simulated board's own state and α say whether anything walked.
"""

from __future__ import annotations

import asyncio
import threading
import time
from collections.abc import Iterator
from contextlib import contextmanager
from pathlib import Path

import can
import pytest

from piezo_ilc.drivers.protocol import codec
from piezo_ilc.drivers.protocol.constants import COMMAND_ID, BoardState, Command, frame_id
from piezo_ilc.service.api.models import AxisState, JogParams, MoveParams
from piezo_ilc.service.axis import Axis
from piezo_ilc.service.config import DaemonConfig
from piezo_ilc.service.errors import CommandRejected
from tests.rig import actuator, boards, daemon_config, running_daemon, wait_for, wait_state

NODE = 1
ESTOP_DEADLINE_S = 0.020  # issue 18: the frame is on the bus within 20 ms of the command
# A listener thread on a loaded 2-core machine may see the frame late; the frame's own
# send stamp (python-can's virtual bus stamps at send) is what the deadline is judged on.
LISTEN_TIMEOUT_S = 2.0


class EStopListener:
    """Stamps ESTOP COMMAND frames to board ``NODE`` seen on a virtual channel."""

    def __init__(self, bus: can.BusABC) -> None:
        self.bus = bus
        self.sent_at: list[float] = []  # the frames' send stamps (time.time())
        self.seen = threading.Event()

    def on_message_received(self, msg: can.Message) -> None:
        if msg.arbitration_id != frame_id(COMMAND_ID, NODE) or msg.is_error_frame:
            return
        if codec.decode_command(msg.data).command is Command.ESTOP:
            self.sent_at.append(msg.timestamp)
            self.seen.set()


@contextmanager
def estop_listener(channel: str) -> Iterator[EStopListener]:
    bus = can.Bus(interface="virtual", channel=channel)
    listener = EStopListener(bus)
    notifier = can.Notifier(bus, [listener.on_message_received], timeout=0.01)
    try:
        yield listener
    finally:
        notifier.stop()
        bus.shutdown()


async def _refused_everything(axis: Axis) -> None:
    """Every motion and campaign command is refused, naming the e-stop."""
    for command in (
        lambda: axis.move(MoveParams(position_m=5e-6)),
        lambda: axis.jog(JogParams(velocity_m_per_s=1e-6)),
        axis.hold,
        axis.zero,
        axis.start,
    ):
        with pytest.raises(CommandRejected, match="e-stop"):
            await command()
    assert not axis.task_running


def _config(tmp_path: Path, channel: str) -> DaemonConfig:
    return daemon_config(tmp_path, [actuator("x", channel, node_id=NODE, operation={
        "min_position_m": -60e-6, "max_position_m": 60e-6, "learning": False})],
        learning_worker="thread")


@pytest.mark.timeout(120)
async def test_estop_without_a_session_reaches_the_board_and_holds_until_clear_fault(
    tmp_path: Path,
) -> None:
    with boards(NODE) as (channel, (board,)), estop_listener(channel) as listener:
        async with running_daemon(_config(tmp_path, channel)) as (daemon, _):
            axis = daemon.axes["x"]
            assert axis.board.session is None  # a fresh daemon: nothing connected yet
            called_at = time.time()
            await axis.estop()
            assert axis.state is AxisState.FAULT
            assert await asyncio.to_thread(listener.seen.wait, LISTEN_TIMEOUT_S)
            latency_s = listener.sent_at[0] - called_at
            print(f"\nESTOP frame on the bus {1e3 * latency_s:.2f} ms after the e-stop "
                  f"command (no session open; {len(listener.sent_at)} frame(s))")
            assert latency_s <= ESTOP_DEADLINE_S
            await wait_for(lambda: board.state is BoardState.FAULT, "board e-stopped", 2.0)
            assert "e-stop latched" in " ".join(axis.status().faults)

            alpha = board.alpha_rad
            await _refused_everything(axis)
            await asyncio.sleep(0.2)
            assert board.alpha_rad == alpha and board.step_frequency_hz == 0.0

            await axis.clear_fault()
            assert axis.state is AxisState.IDLE and not axis.estop_latched
            await axis.move(MoveParams(position_m=2e-6))
            await wait_for(lambda: board.alpha_rad != alpha, "walking after clear_fault", 10.0)


@pytest.mark.timeout(120)
async def test_a_move_right_after_an_estop_is_refused(tmp_path: Path) -> None:
    """The board's heartbeat (up to 50 ms old) does not show the e-stop yet; the axis's own
    latch refuses the move anyway."""
    with boards(NODE) as (channel, (board,)):
        async with running_daemon(_config(tmp_path, channel)) as (daemon, _):
            axis = daemon.axes["x"]
            await axis.move(MoveParams(position_m=3e-6))
            await wait_state(axis, AxisState.HOLDING, timeout_s=20.0)
            estop = asyncio.create_task(axis.estop())
            await asyncio.sleep(0.001)
            with pytest.raises(CommandRejected, match="e-stop"):
                await axis.move(MoveParams(position_m=-3e-6))
            await estop
            await _refused_everything(axis)
            await wait_for(lambda: board.state is BoardState.FAULT, "board e-stopped", 2.0)


@pytest.mark.timeout(120)
async def test_estop_after_a_board_loss_closed_the_session(tmp_path: Path) -> None:
    with boards(NODE) as (channel, (board,)), estop_listener(channel) as listener:
        async with running_daemon(_config(tmp_path, channel)) as (daemon, _):
            axis = daemon.axes["x"]
            await axis.move(MoveParams(position_m=20e-6))
            await wait_for(lambda: board.step_frequency_hz != 0.0, "walking", 10.0)
            board.silent = True  # board lost: the axis faults and closes its session
            await wait_state(axis, AxisState.FAULT, timeout_s=10.0)
            await wait_for(lambda: axis.board.session is None, "session closed", 5.0)
            board.silent = False
            called_at = time.time()
            await axis.estop()
            assert await asyncio.to_thread(listener.seen.wait, LISTEN_TIMEOUT_S)
            latency_s = listener.sent_at[-1] - called_at
            print(f"\nESTOP frame {1e3 * latency_s:.2f} ms after the e-stop (session closed "
                  "by a board loss)")
            assert latency_s <= ESTOP_DEADLINE_S
            await wait_for(lambda: board.state is BoardState.FAULT, "board e-stopped", 2.0)
            await _refused_everything(axis)
