"""The all-nodes companion DBC, generated from ``piezo_board.dbc``.

``piezo_board.dbc`` lists node 0's identifiers (``id = base + node_id``), so standard
tools given it decode node 0's frames and nothing else. ``piezo_board_nodes.dbc`` lists
every message once per node 0..15, named ``<MESSAGE>_N<node>`` at ``base + node``, with
the signals, comments, value tables and frame attributes (cycle times, FD format) of the
base message (copied through cantools' database API, so they are the same objects written
the same way). The board of node n is the DBC node ``BOARD_N<n>``: sender of its frames
and receiver of the host's frames to it.

Regenerate after editing ``piezo_board.dbc``::

    python -m piezo_ilc.drivers.protocol.dbc_nodes

The codec keeps using ``piezo_board.dbc``; a test checks that the committed companion
equals :func:`all_nodes_dbc_text` and decodes what the codec encodes for any node.
"""

from __future__ import annotations

import copy
import sys
from importlib import resources
from pathlib import Path
from typing import Any

import cantools
import cantools.database
from cantools.database.can import Bus, Database, Message, Node

from piezo_ilc.drivers.protocol.codec import DBC_NAME
from piezo_ilc.drivers.protocol.constants import NODE_COUNT, frame_id

NODES_DBC_NAME = "piezo_board_nodes.dbc"
_COMMENT = (
    "Piezo stepper amplifier board protocol (piezo-ilc), every node: message <NAME>_N<n> "
    "is <NAME> of piezo_board.dbc for node n (n = 0..15) at id base + n. GENERATED from "
    "piezo_board.dbc by python -m piezo_ilc.drivers.protocol.dbc_nodes: do not edit. Board of "
    "node n: BOARD_N<n>. See PROTOCOL.md."
)


def node_message_name(name: str, node_id: int) -> str:
    """Name of message ``name`` of node ``node_id`` in the all-nodes DBC."""
    frame_id(0, node_id)  # validates the node id
    return f"{name}_N{node_id}"


BOARD_NODE = "BOARD"


def board_node_name(node_id: int) -> str:
    """DBC node name of the board with ``node_id`` in the all-nodes DBC."""
    frame_id(0, node_id)  # validates the node id
    return f"{BOARD_NODE}_N{node_id}"


def _node_message(message: Any, node_id: int) -> Message:
    board = board_node_name(node_id)
    signals = copy.deepcopy(message.signals)
    for signal in signals:
        signal.receivers = [board if r == BOARD_NODE else r for r in signal.receivers]
    return Message(
        frame_id=frame_id(message.frame_id, node_id),
        name=node_message_name(message.name, node_id),
        length=message.length,
        signals=signals,
        unused_bit_pattern=message.unused_bit_pattern,
        comment=copy.deepcopy(message.comments),
        senders=[board if s == BOARD_NODE else s for s in message.senders],
        send_type=message.send_type,
        cycle_time=message.cycle_time,
        dbc_specifics=copy.deepcopy(message.dbc),
        is_extended_frame=message.is_extended_frame,
        is_fd=message.is_fd,
        bus_name=message.bus_name,
        signal_groups=copy.deepcopy(message.signal_groups),
        strict=True,
        protocol=message.protocol,
    )


def all_nodes_database(base: Any) -> Database:
    """Every message of ``base`` (a node-0 database) for each node 0..15, by identifier."""
    messages = [
        _node_message(message, node_id)
        for message in base.messages
        for node_id in range(NODE_COUNT)
    ]
    messages.sort(key=lambda message: message.frame_id)
    nodes = [copy.deepcopy(node) for node in base.nodes if node.name != BOARD_NODE]
    board = next(node for node in base.nodes if node.name == BOARD_NODE)
    nodes += [Node(board_node_name(n), comment=f"{board.comment} node {n}")
              for n in range(NODE_COUNT)]
    return Database(
        messages=messages,
        nodes=nodes,
        buses=[Bus("", comment=_COMMENT)],
        version=base.version,
        dbc_specifics=copy.deepcopy(base.dbc),
        strict=True,
    )


def all_nodes_dbc_text(base_text: str | None = None) -> str:
    """The text of ``piezo_board_nodes.dbc`` for ``base_text`` (default: the shipped DBC)."""
    if base_text is None:
        base_text = resources.files("piezo_ilc.drivers.protocol").joinpath(DBC_NAME).read_text()
    base = cantools.database.load_string(base_text, database_format="dbc", strict=True)
    text: str = all_nodes_database(base).as_dbc_string()
    return text.replace("\r\n", "\n")  # the repository's text files end lines with LF


def main(argv: list[str] | None = None) -> int:
    """Write the all-nodes DBC next to ``piezo_board.dbc`` (or to the path given)."""
    args = sys.argv[1:] if argv is None else argv
    if len(args) > 1:
        print("usage: python -m piezo_ilc.drivers.protocol.dbc_nodes [OUTPUT.dbc]", file=sys.stderr)
        return 2
    target = Path(args[0]) if args else Path(__file__).with_name(NODES_DBC_NAME)
    target.write_text(all_nodes_dbc_text(), newline="\n")
    print(f"wrote {target}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
