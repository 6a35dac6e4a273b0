"""Campaigns stay inside the travel: `start` refuses one that cannot fit from where the
mover is, with the reason; one that walks back and forth fits; one that finds itself at
the edge while it runs turns (or pauses, when neither direction fits)."""

from __future__ import annotations

import asyncio
import math
from pathlib import Path

import pytest

from piezo_ilc.service.api.models import AxisState
from piezo_ilc.service.axis.campaign import Campaign, inside_travel, travel_problem
from piezo_ilc.service.config import DEFAULT_METRES_PER_COUNT as METRES_PER_COUNT
from piezo_ilc.service.config import CampaignSettings
from piezo_ilc.service.errors import CommandRejected
from tests.rig import actuator, boards, daemon_config, running_daemon, wait_for, wait_state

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


@pytest.mark.timeout(180)
async def test_a_campaign_at_the_edge_of_the_travel_turns(tmp_path: Path) -> None:
    """A campaign that fitted at its start finds the mover nearer the edge than planned
    (here the encoder jumps 60 µm towards +limit between two trials, as a slipped
    reference would): its next trials walk back instead of leaving the soft limits, and it
    finishes; judged from the board's own encoder."""
    limit = 100e-6
    jump_counts = round(60e-6 / METRES_PER_COUNT)
    with boards(1) as (channel, (board,)):
        config = daemon_config(tmp_path, [actuator("x", channel, operation={
            "min_position_m": -limit, "max_position_m": limit},
            campaign={"trials": 8, "step_frequencies_hz": [1.0, 10.0],
                      "cycles_per_trial": None, "min_duration_s": 0.5, "settle_s": 0.3})],
            learning_worker="thread")
        async with running_daemon(config) as (daemon, recorder):
            axis = daemon.axes["x"]
            await axis.start()  # fits from 0: about 53 µm forward, allowances included
            await wait_for(lambda: len(recorder.trials) >= 2, "two trials", 60.0)
            board.zero_offset -= jump_counts  # standing between trials (settle_s)
            highest = 0
            while axis.task_running:
                highest = max(highest, board.position_counts)
                await asyncio.sleep(0.005)
            turned = axis.campaign_turned_trials
            state, reason = axis.state, axis.reason
        highest = max(highest, board.position_counts)
    print(f"\nturned {turned} trial(s); highest {highest * METRES_PER_COUNT * 1e6:.1f} µm "
          f"(limit {limit * 1e6:.0f}); ended {state.value} ({reason})")
    assert highest * METRES_PER_COUNT <= limit  # without the turn: 134 µm
    assert state is AxisState.IDLE, reason
    assert turned >= 1
    assert any(t.mean_step_frequency_hz < 0.0 for t in recorder.trials)


def test_a_trial_that_does_not_fit_either_way_is_not_walked() -> None:
    plan = Campaign(CampaignSettings(step_frequencies_hz=[10.0], cycles_per_trial=10)).plan(0)
    per_cycle = 2.0 * math.pi * KAPPA  # 1.9 µm
    assert inside_travel(plan, 0.0, per_cycle, -100e-6, 100e-6) == plan
    back = inside_travel(plan, 90e-6, per_cycle, -100e-6, 100e-6)
    assert back is not None and back.profile.initial_hz == -10.0 and back.cycles == 10
    # 20.5 cycles of reach (10 + lead-in + a second at 10 Hz): 39 µm, in a 30 µm travel
    assert inside_travel(plan, 0.0, per_cycle, -15e-6, 15e-6) is None
