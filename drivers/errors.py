"""Exception hierarchy of the board driver (one root, builtins mixed in where apt).

Catch :class:`BoardError` for everything the driver raises on purpose (the codec's
:class:`ProtocolError` included). A real ``asyncio.CancelledError`` is never turned into
one of these.
"""

from __future__ import annotations

from typing import TYPE_CHECKING

# The root and the protocol's error are defined with the protocol (which must not depend
# on the host side) and re-exported here: ``drivers.errors.BoardError`` is the same class.
from piezo_ilc.drivers.protocol.errors import BoardError, ProtocolError

if TYPE_CHECKING:
    from piezo_ilc.drivers.protocol.constants import CommandResult, UploadStatus


class BoardTimeout(BoardError, TimeoutError):
    """The board did not answer within the named timeout of the operation."""


class BoardLost(BoardError, ConnectionError):
    """No heartbeat from the board for longer than the silence timeout."""


class BoardReset(BoardLost):
    """The board restarted (its clock went backwards): tables and state are gone."""


class NotConnected(BoardError, RuntimeError):
    """The client is not connected (never connected, or already closed)."""


class UploadRejected(BoardError):
    """The board refused a table transfer; ``status`` says why."""

    def __init__(self, status: UploadStatus, message: str | None = None) -> None:
        self.status = status
        super().__init__(message or f"table upload rejected: {status.name}")


class CommandNacked(BoardError):
    """The board refused a command; ``reason`` is its answer."""

    def __init__(self, command: str, reason: CommandResult) -> None:
        self.command = command
        self.reason = reason
        super().__init__(f"{command} refused by the board: {reason.name}")


class BusError(BoardError, OSError):
    """The CAN bus failed (send error, interface down, error frame)."""


class BusOff(BusError):
    """The CAN controller went bus-off: it no longer takes part in bus traffic."""


__all__ = [
    "BoardError",
    "BoardLost",
    "BoardReset",
    "BoardTimeout",
    "BusError",
    "BusOff",
    "CommandNacked",
    "NotConnected",
    "ProtocolError",
    "UploadRejected",
]
