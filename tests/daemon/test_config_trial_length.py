"""The configuration refuses the trial lengths `set` refuses (issue 18: a campaign whose
cycles_per_trial is too short to learn from was accepted, then every trial refused)."""

from __future__ import annotations

from pathlib import Path
from typing import Any

import pytest

from piezo_ilc.service.api.models import SetParams
from piezo_ilc.service.axis import Axis
from piezo_ilc.service.axis.board import BoardSession
from piezo_ilc.service.config import ActuatorConfig, ConfigError, config_from_mapping
from piezo_ilc.service.errors import CommandRejected
from piezo_ilc.service.ledger import Ledger
from tests.rig import Recorder


def _actuator(fd: bool, **campaign: Any) -> dict[str, Any]:
    return {"name": "x", "fd": fd, "bus": {"interface": "virtual", "channel": "unused", "fd": fd},
            "campaign": {"step_frequencies_hz": [21.0], **campaign}}


def _config(fd: bool, **campaign: Any) -> ActuatorConfig:
    data = {"ledger": {"path": "/nonexistent/ledger.sqlite3"}, "zenoh_enabled": False,
            "actuators": [_actuator(fd, **campaign)]}
    return config_from_mapping(data, source="test").actuators[0]


async def _no_board(_config: ActuatorConfig) -> BoardSession:
    raise AssertionError("set must not need the board")


@pytest.mark.parametrize(("fd", "cycles", "accepted"), [
    (False, 5, False),  # classic CAN, 21 Hz: 17 cycles needed
    (False, 16, False),
    (False, 17, True),
    (True, 5, True),  # FD telemetry carries every sample: 1 cycle is enough
])
async def test_the_configuration_and_set_agree_on_trial_lengths(
    tmp_path: Path, fd: bool, cycles: int, accepted: bool,
) -> None:
    ledger = Ledger(tmp_path / "ledger.sqlite3")
    axis = Axis(_config(fd, cycles_per_trial=20), ledger, _no_board, Recorder())
    try:
        set_refusal: str | None = None
        try:
            await axis.set_params(SetParams(cycles_per_trial=cycles))
        except CommandRejected as exc:
            set_refusal = exc.reason
        config_refusal: str | None = None
        try:
            _config(fd, cycles_per_trial=cycles)
        except ConfigError as exc:
            config_refusal = str(exc)
        assert (set_refusal is None) is accepted and (config_refusal is None) is accepted
        if not accepted:
            assert set_refusal is not None and config_refusal is not None
            reason = set_refusal.removeprefix("set refused: ")
            print(f"\nrefused by both: {reason}")
            assert "needs at least 17 whole cycles" in reason
            assert reason in config_refusal
    finally:
        await axis.shutdown()
        ledger.close()
