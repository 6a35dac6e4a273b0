"""E-stop first: it passes thousands of queued commands; a full lane refuses with a reason."""

from __future__ import annotations

import pytest

from piezo_ilc.service.api.models import AxisState
from tests.operator.estop_bench import SET_COST_S, SETS, measure


@pytest.mark.timeout(120)
async def test_estop_overtakes_three_thousand_queued_set_commands() -> None:
    figures = await measure(SETS, SET_COST_S, capacity=None)
    print("\n" + "\n".join(figures.lines()))
    assert figures.estop_reply.ok and figures.estop_reply.state is AxisState.FAULT
    assert figures.refused == 0  # the lane was made large enough: every set queued
    # The e-stop ran while most of the sets were still waiting: it did not queue.
    assert figures.waiting_at_estop > SETS // 2, figures
    assert figures.sets_done_at_estop < SETS // 2, figures
    # Ratio in one run: waiting for the lane would have taken the remaining sets' time.
    assert figures.dispatch_s < figures.waiting_at_estop * SET_COST_S / 10, figures


@pytest.mark.timeout(120)
async def test_a_full_lane_refuses_with_a_reason_and_estop_still_passes() -> None:
    figures = await measure(SETS, SET_COST_S, capacity=32)
    print("\n" + "\n".join(figures.lines()))
    assert figures.estop_reply.ok and figures.estop_reply.state is AxisState.FAULT
    assert figures.refused > SETS // 2, figures  # refused at once, not queued
    assert figures.waiting_at_estop <= 32
