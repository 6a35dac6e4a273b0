"""Which knot tables the board must hold at a step frequency, and the uploads and
selections that get them into three banks without writing a running one."""

from __future__ import annotations

import numpy as np
import pytest

from piezo_ilc.drivers.protocol.selection import BankContent
from piezo_ilc.service.axis.banks import BoardTable, knots_for, plan_selection
from piezo_ilc.service.learning import WaveformTables, nominal_tables

NOMINAL = nominal_tables(table_length=256)


def _table(shift_v: float, knot_hz: float | None) -> BoardTable:
    volts = NOMINAL.volts.copy()
    volts[2:] += shift_v
    return BoardTable(WaveformTables(volts, NOMINAL.voltage_max, NOMINAL.contact_threshold),
                      knot_hz)


K1, K10, K21 = _table(0.1, 1.0), _table(0.2, 10.0), _table(0.3, 21.0)


def test_the_two_knots_around_the_step_frequency() -> None:
    knots = [K21, K1, K10]  # any order
    assert knots_for(knots, 0.5) == (K1, K1)  # below the range: the lowest alone
    assert knots_for(knots, 1.0) == (K1, K1)
    assert knots_for(knots, 5.0) == (K1, K10)
    assert knots_for(knots, -5.0) == (K1, K10)  # the board blends by |f|
    assert knots_for(knots, 10.0) == (K1, K10)
    assert knots_for(knots, 17.0) == (K10, K21)
    assert knots_for(knots, 40.0) == (K21, K21)  # above: the highest alone
    assert knots_for([], 5.0) is None


def _apply(held: list[BankContent | None], running: tuple[int, int] | None,
           steps: tuple) -> tuple[list[BankContent | None], tuple[int, int] | None]:
    for step in steps:
        for bank, table in step.uploads:
            assert running is None or bank not in running, "wrote a running bank"
            held[bank] = table.content
        running = step.select
    return held, running


@pytest.mark.parametrize("seed", range(300))
def test_any_start_reaches_the_wanted_pair_without_writing_a_running_bank(seed: int) -> None:
    rng = np.random.default_rng(seed)
    tables = [K1, K10, K21, _table(0.4, 1.0), _table(0.5, None)]
    held: list[BankContent | None] = [
        None if rng.random() < 0.3 else tables[rng.integers(len(tables))].content
        for _ in range(3)]
    valid = [b for b in range(3) if held[b] is not None]
    running = None if not valid else (int(rng.choice(valid)), int(rng.choice(valid)))
    low, high = (tables[i] for i in rng.choice(len(tables), 2, replace=False))
    steps = plan_selection(held, running, low, high)
    assert len(steps) <= 2
    held, running = _apply(list(held), running, steps)
    assert running is not None
    assert (held[running[0]], held[running[1]]) == (low.content, high.content)


def test_nothing_to_do_when_the_board_runs_them() -> None:
    held: list[BankContent | None] = [K1.content, K10.content, None]
    assert plan_selection(held, (0, 1), K1, K10) == ()
    one = plan_selection(held, (0, 1), K10, K10)
    assert one[0].uploads == () and one[0].select == (1, 1)


def test_two_new_tables_and_one_free_bank_bridge_with_the_low_one() -> None:
    held: list[BankContent | None] = [K1.content, K10.content, None]
    new_low, new_high = _table(0.7, 10.0), _table(0.8, 21.0)
    steps = plan_selection(held, (0, 1), new_low, new_high)
    assert len(steps) == 2
    assert steps[0].uploads == ((2, new_low),) and steps[0].select == (2, 2)
    assert [b for b, _ in steps[1].uploads] in ([0], [1])
    with pytest.raises(ValueError, match="3 banks"):
        plan_selection([None, None], None, K1, K1)


def test_one_new_table_and_the_free_bank_holding_the_other_bridge_with_that_one() -> None:
    # after a campaign at 17/21 Hz, a trial at 5 Hz whose 1 Hz table is held but not run
    held: list[BankContent | None] = [K10.content, K21.content, K1.content]
    new_high = _table(0.9, 10.0)
    steps = plan_selection(held, (0, 1), K1, new_high)
    assert steps[0].uploads == () and steps[0].select == (2, 2)  # K1 alone: frees 0 and 1
    assert len(steps) == 2 and steps[1].select[0] == 2
    held_after, running = _apply(list(held), (0, 1), steps)
    assert running is not None
    assert (held_after[running[0]], held_after[running[1]]) == (K1.content, new_high.content)
