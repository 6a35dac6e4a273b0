"""E-stop first, end to end: 3000 queued `set` commands (gain changes) in front of an
e-stop query; the ESTOP frame must still reach the bus and the board stop (the figure is
printed; benchmarks/bench_estop.py repeats it)."""

from __future__ import annotations

import pytest

from benchmarks.bench_estop import measure
from piezo_ilc.drivers.protocol.constants import BoardState
from piezo_ilc.service.api.models import AxisState


@pytest.mark.timeout(300)
async def test_estop_frame_is_on_the_bus_ahead_of_3000_queued_sets() -> None:
    figures = await measure(sets=3000)
    print("\n" + "\n".join(figures.lines()))
    assert figures.reply.ok and figures.reply.state is AxisState.FAULT
    assert figures.board_state is BoardState.FAULT
    # most sets were still waiting: the e-stop did not wait for them
    assert figures.sets_waiting > 2000
