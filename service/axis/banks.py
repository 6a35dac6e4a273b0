"""Which learned tables the board must hold, and how to get them into its three banks.

Pure. The rate-aware model is a set of knot tables; at a step frequency f the board runs
the blend of the two knots around |f| (``drivers.protocol.tables.blend_weight``), or the
nearer one alone outside their range. ``knots_for`` says which two; ``plan_selection``
turns "these two, please" into uploads and selections over the three banks, never
writing a bank the board is running: when both wanted tables are new and only one bank is
free, or when the only bank not running holds one of them, a one-bank selection bridges
the two steps (the window learned from starts after the last step).
"""

from __future__ import annotations

import itertools
from collections.abc import Sequence
from dataclasses import dataclass

from piezo_ilc.drivers.protocol.constants import TABLE_BANKS
from piezo_ilc.drivers.protocol.selection import BankContent
from piezo_ilc.drivers.protocol.tables import knot_code
from piezo_ilc.service.learning import WaveformTables


@dataclass(frozen=True)
class BoardTable:
    """A table the board may hold: its tables and the knot it is blended at, |f| [Hz] (the
    board blends by |f_α|; the host picks the direction's knots; None: no knot)."""

    tables: WaveformTables
    knot_hz: float | None

    @property
    def content(self) -> BankContent:
        """What the board reports for a bank holding it (data CRC, knot code)."""
        return BankContent(self.tables.crc32(), knot_code(self.knot_hz))


@dataclass(frozen=True)
class SelectionStep:
    """Upload these (bank, table) pairs, then run banks (low, high)."""

    uploads: tuple[tuple[int, BoardTable], ...]
    select: tuple[int, int]


def knots_for(
    knots: Sequence[BoardTable], step_frequency_hz: float
) -> tuple[BoardTable, BoardTable] | None:
    """The two knots the board blends at ``step_frequency_hz`` (the same one twice outside
    their range); None without knots. ``knots`` are those of the direction of motion, as
    the learner chose them (each with a knot frequency)."""
    ordered = sorted(knots, key=lambda k: k.knot_hz or 0.0)
    if not ordered:
        return None
    f = abs(step_frequency_hz)
    if f <= (ordered[0].knot_hz or 0.0):
        return ordered[0], ordered[0]
    for low, high in itertools.pairwise(ordered):
        if f <= (high.knot_hz or 0.0):
            return low, high
    return ordered[-1], ordered[-1]


def plan_selection(
    held: Sequence[BankContent | None],
    running: tuple[int, int] | None,
    low: BoardTable,
    high: BoardTable,
) -> tuple[SelectionStep, ...]:
    """Steps that make the board run (low, high), given what its banks hold.

    Parameters
    ----------
    held : sequence of BankContent or None
        What each bank holds (None: nothing valid), as the board's heartbeat reports.
    running : (int, int) or None
        The banks of the running selection (never written).
    low, high : BoardTable
        The wanted tables (the same object for a one-bank selection).

    Returns
    -------
    tuple of SelectionStep
        Empty when the board already runs them; one step, or two: when both tables are
        new and only one bank is free (the first step runs the low table alone), or when
        one is new and the bank not running holds the other (the first step runs that
        one alone, uploading nothing).
    """
    if len(held) != TABLE_BANKS:
        raise ValueError(f"the board has {TABLE_BANKS} banks, got {len(held)} reports")
    holding = list(held)

    def bank_of(table: BoardTable) -> int | None:
        content = table.content
        for bank, present in enumerate(holding):
            if present == content:
                return bank
        return None

    wanted = [low] if low.content == high.content else [low, high]
    banks = [bank_of(t) for t in wanted]
    target = (banks[0], banks[-1])
    if None not in target and running == target:
        return ()
    busy = set() if running is None else set(running)
    free = [b for b in range(TABLE_BANKS) if b not in busy and b not in banks]
    missing = [i for i, b in enumerate(banks) if b is None]
    if missing and not free:
        # the board runs two banks and the third holds the other wanted table: that one
        # alone first, which frees the running pair
        held_bank = next(b for b in banks if b is not None)
        bridge = SelectionStep((), (held_bank, held_bank))
        return (bridge, *plan_selection(holding, (held_bank, held_bank), low, high))
    if len(missing) > len(free):
        # both new, one free bank: the low table alone first, which frees a bank
        first_bank = free[0]
        first = SelectionStep(((first_bank, wanted[0]),), (first_bank, first_bank))
        holding[first_bank] = wanted[0].content
        rest = plan_selection(holding, (first_bank, first_bank), low, high)
        return (first, *rest)
    uploads = []
    for i in missing:
        bank = free.pop(0)
        uploads.append((bank, wanted[i]))
        banks[i] = bank
    low_bank, high_bank = banks[0], banks[-1]
    assert low_bank is not None and high_bank is not None
    return (SelectionStep(tuple(uploads), (low_bank, high_bank)),)
