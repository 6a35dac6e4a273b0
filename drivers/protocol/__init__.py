"""The board protocol: DBC, identifiers, pure codecs and the table transfer format.

Shared by the host driver and the simulated board; no I/O here.
"""

from piezo_ilc.drivers.protocol.constants import (
    BoardState,
    Command,
    CommandResult,
    FaultFlag,
    UploadStatus,
    frame_id,
    split_id,
)

__all__ = [
    "BoardState",
    "Command",
    "CommandResult",
    "FaultFlag",
    "UploadStatus",
    "frame_id",
    "split_id",
]
