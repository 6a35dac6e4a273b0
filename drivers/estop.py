"""The e-stop without a session: one ESTOP COMMAND frame put on a bus by whoever holds it.

An e-stop must reach a board that no client is connected to (a daemon that never opened a
session, or one that closed it after a board loss). The frame needs nothing a session
keeps: the command, a token and the board's identifier. The board's COMMAND_ACK to it
matches no client's request (clients match an acknowledgement by token and command; at
most a client's own ESTOP that happens to hold token 0 sees it answered, which is true).
"""

from __future__ import annotations

import can

from piezo_ilc.drivers.bus import CanTransport
from piezo_ilc.drivers.protocol import codec
from piezo_ilc.drivers.protocol.constants import COMMAND_ID, Command, frame_id

SESSIONLESS_TOKEN = 0  # any byte would do; the acknowledgement is not awaited


def estop_message(node_id: int) -> can.Message:
    """The ESTOP COMMAND frame for board ``node_id`` (ValueError outside 0..15)."""
    data = codec.encode_command(codec.make_command(Command.ESTOP, SESSIONLESS_TOKEN))
    return can.Message(arbitration_id=frame_id(COMMAND_ID, node_id), data=data,
                       is_extended_id=False)


def send_estop(transport: CanTransport, node_id: int) -> None:
    """Put the ESTOP frame for board ``node_id`` on ``transport``'s bus now, before
    returning (BusError when the bus refuses it)."""
    transport.send(estop_message(node_id))
