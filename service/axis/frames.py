"""The machine frame and the user's zero. Pure.

The machine frame is the board's encoder counts since its power-up (the daemon never sends
ZERO_POSITION): soft limits, the travel window and every plan are in it, so ``zero`` can
never move the limits. ``zero`` stores a user offset, the machine counts where the user
said 0, with the board time it was taken; operators see positions and limits in the user
frame (machine − offset). A board that restarted since (its clock is earlier than at the
zero) counts from 0 again: the offset is void and the position unknown until the next
``zero``. Before the daemon has read the board's encoder at all, the position is unknown
too (never a 0.0 that merely is the default).
"""

from __future__ import annotations

import math
from dataclasses import dataclass


@dataclass(frozen=True)
class UserZero:
    """Where the user set zero: machine counts, and the board's clock [s] at that moment."""

    counts: int
    board_time_s: float

    def to_text(self) -> str:
        return f"{self.counts} {self.board_time_s!r}"

    @classmethod
    def from_text(cls, text: str) -> UserZero | None:
        """The stored form back (None when it does not parse: no zero, not a crash)."""
        try:
            counts, board_time = text.split()
            zero = cls(int(counts), float(board_time))
        except ValueError:
            return None
        return zero if math.isfinite(zero.board_time_s) and zero.board_time_s >= 0.0 else None


class PositionFrame:
    """An axis's machine frame and user zero (see the module docstring)."""

    def __init__(self, metres_per_count: float, zero: UserZero | None = None) -> None:
        self.metres_per_count = metres_per_count
        self.zero = zero
        self.known = False  # the board's encoder has been read in a valid frame
        self.void_reason: str | None = None  # why it is not known, once read

    @property
    def offset_m(self) -> float:
        return 0.0 if self.zero is None else self.zero.counts * self.metres_per_count

    def board_read(self, board_time_s: float, restarted: bool = False) -> None:
        """The board's encoder was read at ``board_time_s``; ``restarted``: the session saw
        the board restart since the last read (its clock alone says so only while it is
        still earlier than at the zero)."""
        zero = self.zero
        if zero is not None and restarted:
            self.known = False
            self.void_reason = (
                "position unknown: the board restarted since `zero` (its encoder counts "
                "from power-up again): zero the axis again")
            return
        if zero is not None and board_time_s < zero.board_time_s:
            self.known = False
            self.void_reason = (
                f"position unknown: the board restarted since `zero` (its clock reads "
                f"{board_time_s:.3f} s, {zero.board_time_s:.3f} s at the zero; its encoder "
                "counts from power-up again): zero the axis again")
            return
        self.known, self.void_reason = True, None

    def set_zero(self, counts: int, board_time_s: float) -> UserZero:
        self.zero = UserZero(int(counts), float(board_time_s))
        self.known, self.void_reason = True, None
        return self.zero

    def user_m(self, machine_m: float) -> float:
        return machine_m - self.offset_m

    def machine_m(self, user_m: float) -> float:
        return user_m + self.offset_m

    def unknown_reason(self) -> str | None:
        """Why no position can be given or planned from (None: it can)."""
        if self.known:
            return None
        return self.void_reason or (
            "position unknown: the daemon has not read the board's encoder yet")
