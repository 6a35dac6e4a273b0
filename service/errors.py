"""The daemon's exception hierarchy: one root, builtins mixed in where apt.

Catch :class:`DaemonError` for everything the daemon raises on purpose. Errors of the
layers below keep their own roots (``drivers.errors.BoardError`` for the board and the bus,
``service.learning.LearningError`` for the learning core) and are translated at the
boundary where the daemon gives them a meaning (``raise ... from``). A real
``asyncio.CancelledError`` is never turned into one of these.
"""

from __future__ import annotations


class DaemonError(Exception):
    """Root of the daemon's own errors."""


class StartupError(DaemonError):
    """The daemon cannot start: bus unreachable, ledger unusable, a stored state that does
    not fit the configuration."""


class CommandRejected(DaemonError, ValueError):
    """A command that is not allowed in the current state, or has invalid arguments."""

    def __init__(self, reason: str) -> None:
        super().__init__(reason)
        self.reason = reason


class BoardUnresponsive(DaemonError, TimeoutError):
    """A board operation did not complete within the daemon's timeout for it."""


class EStopLatched(DaemonError):
    """The board reports its e-stop latched (from this daemon or any other node)."""


class TrialTimeout(DaemonError, TimeoutError):
    """The trial's alpha range was not covered in time (board stalled or stream silent)."""


class TrialDataError(DaemonError, ValueError):
    """Telemetry that cannot belong to one trial (non-finite, alpha running backwards)."""


class ProfileError(DaemonError, ValueError):
    """An f_alpha profile that cannot be run (empty, non-positive or non-finite values)."""


class TrajectoryError(DaemonError, ValueError):
    """A motion that cannot be planned (non-finite end points, non-positive bounds)."""


class FollowingError(DaemonError):
    """The position left its reference by more than the following-error limit."""


class TelemetryStalled(DaemonError, TimeoutError):
    """No telemetry while the axis controls the position: it cannot close the loop."""


class LedgerError(DaemonError):
    """The ledger cannot be opened or written."""


class LedgerCorruptError(LedgerError, ValueError):
    """A stored row cannot be decoded (the message names the table and row)."""


class InvalidTransition(DaemonError, RuntimeError):
    """A lifecycle transition the axis's transition table does not allow (a daemon bug)."""
