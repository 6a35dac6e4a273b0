"""Bank selection rules (pure): the selection CRC, what may be selected, the blend and the
sample where a new selection takes over."""

from __future__ import annotations

import math
import struct
import zlib

import numpy as np
import pytest

from piezo_ilc.drivers.protocol.constants import ALPHA_UNITS_PER_CYCLE, CommandResult
from piezo_ilc.drivers.protocol.selection import (
    BankContent,
    blend_output,
    check_selection,
    high_weight,
    next_cycle_boundary,
    selection_crc,
    switch_index,
)
from piezo_ilc.drivers.protocol.tables import knot_code, sample_tables

LOW = BankContent(0x11111111, knot_code(2.0))
HIGH = BankContent(0x22222222, knot_code(8.0))


def test_one_bank_selection_is_named_by_its_data_crc() -> None:
    assert selection_crc(LOW, LOW) == LOW.crc32
    assert selection_crc(BankContent(7, 0), BankContent(7, 0)) == 7


def test_two_bank_selection_crc_covers_both_crcs_and_knots_in_order() -> None:
    expected = zlib.crc32(struct.pack("<4sIIII", b"PZSL", LOW.crc32, LOW.knot_code,
                                      HIGH.crc32, HIGH.knot_code))
    assert selection_crc(LOW, HIGH) == expected
    assert selection_crc(HIGH, LOW) != expected  # order matters
    moved = BankContent(HIGH.crc32, knot_code(9.0))
    assert selection_crc(LOW, moved) != expected  # a knot moved is another selection
    assert len({selection_crc(LOW, HIGH), LOW.crc32, HIGH.crc32}) == 3


def test_what_may_be_selected() -> None:
    knotless = BankContent(5, 0)
    contents = (LOW, HIGH, knotless)
    assert check_selection(0, 1, contents) is CommandResult.OK
    assert check_selection(2, 2, contents) is CommandResult.OK  # alone, no knot needed
    assert check_selection(1, 0, contents) is CommandResult.BAD_SELECTION  # knots reversed
    assert check_selection(0, 2, contents) is CommandResult.BAD_SELECTION  # no knot
    assert check_selection(0, 3, contents) is CommandResult.BAD_BANK
    assert check_selection(0, 1, (LOW, None, None)) is CommandResult.NO_TABLE
    same_knot = (LOW, BankContent(9, LOW.knot_code), None)
    assert check_selection(0, 1, same_knot) is CommandResult.BAD_SELECTION


def test_blend_is_linear_in_log_frequency_and_the_nearer_bank_runs_alone_outside() -> None:
    assert high_weight(4.0, LOW, HIGH) == pytest.approx(0.5)  # ln 4 halfway ln 2 .. ln 8
    assert high_weight(-4.0, LOW, HIGH) == pytest.approx(0.5)  # either direction
    assert high_weight(1.0, LOW, HIGH) == 0.0 and high_weight(0.0, LOW, HIGH) == 0.0
    assert high_weight(30.0, LOW, HIGH) == 1.0
    assert high_weight(4.0, LOW, LOW) == 0.0
    rng = np.random.default_rng(0)
    low_tables, high_tables = rng.normal(size=(4, 256)), rng.normal(size=(4, 512))
    alpha = rng.uniform(-20.0, 20.0, 50)
    w = math.log(3.0 / 2.0) / math.log(8.0 / 2.0)
    np.testing.assert_allclose(
        blend_output(low_tables, high_tables, high_weight(3.0, LOW, HIGH), alpha),
        (1 - w) * sample_tables(low_tables, alpha) + w * sample_tables(high_tables, alpha),
        rtol=0, atol=1e-12)


def test_cycle_boundaries_in_either_direction() -> None:
    cycle = ALPHA_UNITS_PER_CYCLE
    assert next_cycle_boundary(10, 1) == cycle
    assert next_cycle_boundary(cycle, 1) == 2 * cycle  # strictly beyond
    assert next_cycle_boundary(-10, 1) == 0
    assert next_cycle_boundary(10, -1) == 0
    assert next_cycle_boundary(0, -1) == -cycle
    assert next_cycle_boundary(-cycle - 1, -1) == -2 * cycle


def test_switch_sample_is_the_first_at_or_beyond_the_angle_in_the_direction_of_motion() -> None:
    forward = np.arange(100, 200, 7, dtype=np.int64)
    assert switch_index(forward, 128, 1) == 4  # 128 is the first sample >= 128
    assert switch_index(forward, 129, 1) == 5
    assert switch_index(forward, 50, 1) == 0  # already passed: at once
    assert switch_index(forward, 500, 1) is None  # not reached in this tick
    backward = forward[::-1].copy()
    assert switch_index(backward, 128, -1) == int(np.flatnonzero(backward <= 128)[0])
    assert switch_index(backward, 500, -1) == 0
    assert switch_index(forward, 500, 0) == 0  # not walking: at once
    assert switch_index(np.zeros(0, dtype=np.int64), 0, 1) is None
