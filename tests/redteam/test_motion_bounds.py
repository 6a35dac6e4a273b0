"""Red team: numbers a motion command carries are physically bounded (issue 18). A jog of
±5e-324 m/s or a move bound of 5e-324 / 1e-300 Hz ran away or never ended; now each is
refused with the reason, by the schema (any peer's payload) or by the axis (with its κ),
and the board never walks."""

from __future__ import annotations

import math
from pathlib import Path

import pytest
from pydantic import ValidationError

from piezo_ilc.service.api.models import JogParams, MoveParams
from piezo_ilc.service.errors import CommandRejected
from tests.rig import actuator, boards, daemon_config, running_daemon


@pytest.mark.parametrize("velocity", [5e-324, -5e-324, 1e-300, 1e-12, 2.0, -1e300])
def test_a_jog_speed_outside_the_physical_range_is_refused_by_the_schema(
    velocity: float,
) -> None:
    with pytest.raises(ValidationError, match="outside"):
        JogParams(velocity_m_per_s=velocity)


@pytest.mark.parametrize("bound", [5e-324, 1e-300, 0.5, 101.0, math.nan, math.inf])
def test_a_move_bound_outside_the_physical_range_is_refused_by_the_schema(bound: float) -> None:
    with pytest.raises(ValidationError):
        MoveParams(position_m=1e-6, max_step_frequency_hz=bound)


@pytest.mark.timeout(60)
async def test_the_axis_refuses_a_jog_slower_than_a_move_may_walk(tmp_path: Path) -> None:
    with boards(1) as (channel, (board,)):
        config = daemon_config(tmp_path, [actuator("x", channel, operation={
            "min_position_m": -60e-6, "max_position_m": 60e-6, "learning": False})])
        async with running_daemon(config) as (daemon, _):
            axis = daemon.axes["x"]
            alpha = board.alpha_rad
            # 1e-8 m/s passes the schema but is 0.005 Hz at κ = 3e-7 m/rad: a move that
            # would take hours; 1e-3 m/s is 530 Hz, above the configured 21 Hz
            for velocity, reason in ((1e-8, "below the 1 Hz"), (-1e-8, "below the 1 Hz"),
                                     (1e-3, "max_step_frequency_hz")):
                with pytest.raises(CommandRejected, match=reason):
                    await axis.jog(JogParams(velocity_m_per_s=velocity))
            with pytest.raises(CommandRejected, match="max_step_frequency_hz"):
                await axis.move(MoveParams(position_m=1e-6, max_step_frequency_hz=50.0))
            assert not axis.task_running and board.alpha_rad == alpha
