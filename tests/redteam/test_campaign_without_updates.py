"""Red team: a campaign in which no update could be computed is never "campaign
finished" (issue 18: a learning process that died on every trial, 20 of 20 updates
refused, ended IDLE "campaign finished"). It pauses after a few trials in a row without
an update, with the reason; walked to its end without a single update it faults and is
closed as aborted, with the reason, in the ledger too."""

from __future__ import annotations

import sqlite3
from pathlib import Path

import pytest

from piezo_ilc.service import learning_worker
from piezo_ilc.service.api.models import AxisState
from piezo_ilc.service.axis.runner import MAX_TRIALS_WITHOUT_UPDATE
from tests.daemon.worker_faults import die_in_child
from tests.rig import actuator, boards, daemon_config, running_daemon, wait_state


def _campaigns(path: Path) -> list[tuple[str, str | None]]:
    with sqlite3.connect(path) as conn:
        rows = conn.execute("SELECT status, reason FROM campaigns ORDER BY id").fetchall()
    return [(str(a), b) for a, b in rows]


@pytest.mark.timeout(240)
async def test_a_campaign_whose_learning_process_dies_pauses_then_faults(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch,
) -> None:
    monkeypatch.setattr(learning_worker, "learn_once", die_in_child)
    trials = MAX_TRIALS_WITHOUT_UPDATE + 1
    with boards(1) as (channel, _):
        config = daemon_config(
            tmp_path, [actuator("x", channel, campaign={"trials": trials})],
            learning_worker="process")
        async with running_daemon(config) as (daemon, recorder):
            axis = daemon.axes["x"]
            await axis.start()
            await wait_state(axis, AxisState.PAUSED, AxisState.IDLE, AxisState.FAULT,
                             timeout_s=120.0)
            assert axis.state is AxisState.PAUSED, axis.reason
            print(f"\npaused: {axis.reason}")
            assert axis.reason is not None
            assert f"no update could be computed in {MAX_TRIALS_WITHOUT_UPDATE} trials" in (
                axis.reason)
            assert "the learning process died" in axis.reason
            assert _campaigns(config.ledger.path)[-1][0] == "paused"
            await axis.resume()
            await wait_state(axis, AxisState.IDLE, AxisState.FAULT, timeout_s=120.0)
            print(f"ended: {axis.state.value}: {axis.reason}")
            assert axis.state is AxisState.FAULT
            assert axis.reason is not None and "without a single update" in axis.reason
            assert [t.update_applied for t in recorder.trials_of("x")] == [False] * trials
    status, reason = _campaigns(config.ledger.path)[-1]
    assert status == "aborted" and reason is not None and "without a single update" in reason
