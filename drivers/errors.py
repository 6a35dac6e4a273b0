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
    """The board refused a table transfer; ``status`` says why, ``board_crc`` is the CRC32
    the board computed over the data it received (None when it reported none)."""

    def __init__(self, status: UploadStatus, message: str | None = None, *,
                 board_crc: int | None = None) -> None:
        self.status = status
        self.board_crc = board_crc
        detail = "" if board_crc is None else f" (board computed CRC {board_crc:#010x})"
        super().__init__(message or f"table upload rejected: {status.name}{detail}")


class UploadNotConfirmed(BoardError):
    """The board answered ACCEPTED, but no heartbeat after it showed the bank holding that
    table (CRC and knot): the verdict is not believed (a forged or stale UPLOAD_RESULT)."""

    def __init__(self, bank: int, expected_crc: int, expected_knot_code: int,
                 reported: str) -> None:
        self.bank = bank
        self.expected_crc = expected_crc
        self.expected_knot_code = expected_knot_code
        super().__init__(
            f"upload to bank {bank} not confirmed: expected CRC {expected_crc:#010x} knot code "
            f"{expected_knot_code}, the board's heartbeat shows {reported}"
        )


class TableMismatch(BoardError):
    """The board's heartbeat reports a running selection CRC other than the one this client
    activated: the board runs tables the host did not choose (``reported`` 0: none)."""

    def __init__(self, expected: int, reported: int,
                 selection: tuple[int, int] | None) -> None:
        self.expected = expected
        self.reported = reported
        self.selection = selection
        banks = "no selection" if selection is None else f"banks {selection}"
        super().__init__(
            f"board runs selection CRC {reported:#010x} ({banks}), the host activated "
            f"{expected:#010x}"
        )


class BoardEStopped(BoardError):
    """The board latched an e-stop (ESTOP bit or state FAULT, sent by any node): outputs are
    at 0 V until an explicit CLEAR_FAULT (which the client never sends on its own)."""

    def __init__(self, message: str, *, fault_flags: int = 0) -> None:
        self.fault_flags = fault_flags
        super().__init__(message)


class CommandNacked(BoardError):
    """The board refused a command; ``reason`` is its answer."""

    def __init__(self, command: str, reason: CommandResult) -> None:
        self.command = command
        self.reason = reason
        super().__init__(f"{command} refused by the board: {reason.name}")


class BoardProtocolMismatch(BoardError, ConnectionError):
    """The board speaks another protocol version than this host (a version-2 board sends
    no QUEUE_STATUS and walks only while a 50 Hz set-point stream feeds it)."""


class BusError(BoardError, OSError):
    """The CAN bus failed (send error, interface down, error frame)."""


class BusOff(BusError):
    """The CAN controller went bus-off: it no longer takes part in bus traffic."""


__all__ = [
    "BoardEStopped",
    "BoardError",
    "BoardLost",
    "BoardReset",
    "BoardTimeout",
    "BusError",
    "BusOff",
    "CommandNacked",
    "NotConnected",
    "ProtocolError",
    "TableMismatch",
    "UploadNotConfirmed",
    "UploadRejected",
]
