"""Root of the driver's exception hierarchy and the protocol's own error.

They live in the protocol package so that the protocol definition (codec, table
transfer) depends on nothing host-side: the simulated board imports them from here,
the host driver re-exports them from :mod:`drivers.errors` (the same classes).
"""

from __future__ import annotations


class BoardError(Exception):
    """Root of every error raised by ``drivers``."""


class ProtocolError(BoardError, ValueError):
    """Malformed data: a frame, a table transfer or an argument outside the protocol."""
