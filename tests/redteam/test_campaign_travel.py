"""Campaigns stay inside the travel: `start` refuses one that cannot fit from where the
mover is, with the reason; one that walks back and forth fits."""

from __future__ import annotations

from pathlib import Path

import pytest

from piezo_ilc.service.api.models import AxisState
from piezo_ilc.service.axis.campaign import travel_problem
from piezo_ilc.service.config import CampaignSettings
from piezo_ilc.service.errors import CommandRejected
from tests.rig import actuator, boards, daemon_config, running_daemon, wait_state

KAPPA = 3e-7
ALTERNATING = [1.0, -1.0, 10.0, -10.0, 21.0, -21.0, 17.0, -17.0]


def test_the_paper_campaign_walks_half_a_millimetre_one_way() -> None:
    forward = CampaignSettings()  # 20 trials at 1, 10, 21, 17 Hz, all forward
    problem = travel_problem(forward, 0.0, KAPPA, -100e-6, 100e-6)
    assert problem is not None and "max_position_m" in problem and "both" in problem
    assert travel_problem(forward, 0.0, KAPPA, -1e-3, 1e-3) is None  # the default travel
    back_and_forth = CampaignSettings(trials=40, step_frequencies_hz=ALTERNATING)
    assert travel_problem(back_and_forth, 0.0, KAPPA, -100e-6, 100e-6) is None
    # from near the edge it does not fit either way round
    assert travel_problem(back_and_forth, 90e-6, KAPPA, -100e-6, 100e-6) is not None


@pytest.mark.timeout(120)
async def test_start_refuses_a_campaign_that_leaves_the_soft_limits(tmp_path: Path) -> None:
    with boards(1) as (channel, _):
        config = daemon_config(tmp_path, [actuator("x", channel, operation={
            "min_position_m": -100e-6, "max_position_m": 100e-6},
            campaign={"trials": 20, "step_frequencies_hz": [1.0, 10.0, 21.0, 17.0],
                      "cycles_per_trial": None})])
        async with running_daemon(config) as (daemon, _):
            axis = daemon.axes["x"]
            with pytest.raises(CommandRejected, match="beyond the soft limit max_position_m"):
                await axis.start()
            assert axis.state is AxisState.IDLE and not axis.task_running
    with boards(1) as (channel, _):
        config = daemon_config(tmp_path / "2", [actuator("x", channel, operation={
            "min_position_m": -100e-6, "max_position_m": 100e-6},
            campaign={"trials": 8, "step_frequencies_hz": ALTERNATING,
                      "cycles_per_trial": None})])
        async with running_daemon(config) as (daemon, _):
            axis = daemon.axes["x"]
            await axis.start()
            await wait_state(axis, AxisState.RUNNING, timeout_s=30.0)
            await axis.stop()
