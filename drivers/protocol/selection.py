"""Bank selection: which banks the board blends, the CRC that names a selection, and the
rule for where a new selection takes over. Pure functions shared by host and board.

The board holds three banks. It runs a *selection* of two of them (low, high; the same
bank twice runs that bank alone) and outputs, on all four channels,

    (1 − w)·T_low(α) + w·T_high(α),   w = blend_weight(f_α in use, knot_low, knot_high)

(:func:`piezo_ilc.drivers.protocol.tables.blend_weight`: linear in ln|f_α|, clipped to
[0, 1], so outside the pair's knots the nearer bank runs alone). Two different banks need
knots with knot_low < knot_high; a one-bank selection may use a bank without a knot.
"""

from __future__ import annotations

import struct
import zlib
from dataclasses import dataclass

import numpy as np
import numpy.typing as npt

from piezo_ilc.drivers.protocol.constants import (
    ALPHA_UNITS_PER_CYCLE,
    TABLE_BANKS,
    CommandResult,
)
from piezo_ilc.drivers.protocol.tables import blend_weight, knot_hz, sample_tables

_SELECTION_MAGIC = b"PZSL"
_SELECTION_RECORD = struct.Struct("<4sIIII")


@dataclass(frozen=True)
class BankContent:
    """What one bank holds, as the selection CRC sees it: data CRC32 and knot (wire code)."""

    crc32: int
    knot_code: int = 0  # 0: no knot

    @property
    def knot_hz(self) -> float | None:
        return knot_hz(self.knot_code)


def selection_crc(low: BankContent, high: BankContent) -> int:
    """CRC32 that identifies a selection exactly (what STATUS.selection_crc reports).

    A one-bank selection (the same content twice) is identified by that bank's data CRC:
    the board then outputs that table alone, whatever its knot. Two banks: zlib.crc32 of
    b"PZSL" + (low CRC, low knot code, high CRC, high knot code) as little-endian uint32.
    """
    if low == high:
        return low.crc32 & 0xFFFFFFFF
    record = _SELECTION_RECORD.pack(_SELECTION_MAGIC, low.crc32 & 0xFFFFFFFF, low.knot_code,
                                    high.crc32 & 0xFFFFFFFF, high.knot_code)
    return zlib.crc32(record) & 0xFFFFFFFF


def check_selection(low: int, high: int,
                    contents: tuple[BankContent | None, ...]) -> CommandResult:
    """The board's verdict on selecting (low, high) given what each bank holds (None: empty).

    BAD_BANK for a bank outside 0..2, NO_TABLE for an empty bank, BAD_SELECTION for two
    different banks without knots in strictly increasing order; else OK.
    """
    if not (0 <= low < TABLE_BANKS and 0 <= high < TABLE_BANKS):
        return CommandResult.BAD_BANK
    low_content, high_content = contents[low], contents[high]
    if low_content is None or high_content is None:
        return CommandResult.NO_TABLE
    if low != high and not (0 < low_content.knot_code < high_content.knot_code):
        return CommandResult.BAD_SELECTION
    return CommandResult.OK


def high_weight(step_frequency_hz: float, low: BankContent, high: BankContent) -> float:
    """Weight w of the high bank at ``step_frequency_hz`` (0 for a one-bank selection)."""
    low_knot, high_knot = low.knot_hz, high.knot_hz
    if low == high or low_knot is None or high_knot is None:
        return 0.0
    return float(blend_weight(step_frequency_hz, low_knot, high_knot))


def blend_output(low_tables: npt.ArrayLike, high_tables: npt.ArrayLike, weight: float,
                 alpha: npt.ArrayLike) -> npt.NDArray[np.float64]:
    """The board's output (C, N) at ``alpha``: (1 − w)·T_low(α) + w·T_high(α).

    The tables may differ in length (each is interpolated on its own grid).
    """
    low_values = sample_tables(low_tables, alpha)
    if weight == 0.0:
        return low_values
    high_values = sample_tables(high_tables, alpha)
    if weight == 1.0:
        return high_values
    result: npt.NDArray[np.float64] = (1.0 - weight) * low_values + weight * high_values
    return result


def next_cycle_boundary(alpha_raw: int, direction: int) -> int:
    """The next multiple of 2π (in α units, 2^16 per cycle) strictly beyond ``alpha_raw``
    in the direction of motion (+1 forward, −1 backward)."""
    cycle = ALPHA_UNITS_PER_CYCLE
    if direction >= 0:
        return (alpha_raw // cycle + 1) * cycle
    return -((-alpha_raw) // cycle + 1) * cycle


def switch_index(alpha_raw: npt.NDArray[np.int64], target_raw: int, direction: int) -> int | None:
    """Index of the first sample at or beyond ``target_raw`` in the direction of motion
    (the sample where a pending selection takes over), None when no sample reaches it.

    ``alpha_raw``: the samples' α in units of 2π/2^16 (as on the wire, rounded); a target
    already passed gives index 0. ``direction`` 0 (not walking) also gives 0.
    """
    if alpha_raw.size == 0:
        return None
    if direction > 0:
        reached = alpha_raw >= target_raw
    elif direction < 0:
        reached = alpha_raw <= target_raw
    else:
        return 0
    hits = np.flatnonzero(reached)
    return int(hits[0]) if hits.size else None
