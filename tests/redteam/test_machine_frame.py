"""Soft limits live in the machine frame: `zero` never moves them; a position is never a
default 0.0: unknown until the board's encoder is read, void after a board restart."""

from __future__ import annotations

from pathlib import Path

import pytest

from piezo_ilc.drivers.protocol.constants import METRES_PER_COUNT
from piezo_ilc.service.api.models import MoveParams
from piezo_ilc.service.axis.positioning import run_moves
from piezo_ilc.service.errors import CommandRejected
from tests.daemon.operation_rig import seed_ledger
from tests.rig import actuator, boards, daemon_config, running_daemon, wait_for

LIMIT_M = 30e-6


def _config(tmp_path: Path, channel: str) -> object:
    return daemon_config(tmp_path, [actuator("x", channel, operation={
        "min_position_m": -LIMIT_M, "max_position_m": LIMIT_M, "learning": False})])


@pytest.mark.timeout(240)
async def test_ten_rounds_of_move_and_zero_stay_inside_the_machine_limits(
        tmp_path: Path) -> None:
    with boards(1) as (channel, (board,)):
        seed_ledger(tmp_path / "ledger.sqlite3")
        async with running_daemon(_config(tmp_path, channel)) as (daemon, _):  # type: ignore[arg-type]
            axis = daemon.axes["x"]
            refused = 0
            for _ in range(10):
                try:
                    await run_moves(axis, [28e-6])
                except CommandRejected as exc:
                    refused += 1
                    assert "soft limit" in str(exc) and "machine frame" in str(exc)
                await axis.stop()
                await axis.zero()
                machine = board.position_counts * METRES_PER_COUNT
                assert -LIMIT_M - 50e-9 <= machine <= LIMIT_M + 50e-9
                status = axis.status()
                assert status.max_position_m is not None and status.max_position_m <= LIMIT_M
    assert refused >= 8  # only the first move (and a second, from near 0) fits
    assert board.position_counts * METRES_PER_COUNT <= LIMIT_M + 50e-9


@pytest.mark.timeout(240)
async def test_a_restarted_daemon_says_unknown_until_it_read_the_encoder(
        tmp_path: Path) -> None:
    with boards(1) as (channel, (board,)):
        seed_ledger(tmp_path / "ledger.sqlite3")
        async with running_daemon(_config(tmp_path, channel)) as (daemon, _):  # type: ignore[arg-type]
            axis = daemon.axes["x"]
            await run_moves(axis, [5e-6])
            await axis.stop()
            await axis.zero()
            await run_moves(axis, [4e-6])
            await axis.stop()
        # a new daemon on the same board and ledger
        async with running_daemon(_config(tmp_path, channel)) as (daemon, _):  # type: ignore[arg-type]
            axis = daemon.axes["x"]
            status = axis.status()
            assert status.position_m is None and status.machine_position_m is None
            outcome, = await run_moves(axis, [4e-6])  # reads the encoder first
            assert outcome.final_rms_m < 10e-9
            user = axis.status().position_m
            assert user is not None
            machine = board.position_counts * METRES_PER_COUNT
            assert user == pytest.approx(machine - axis.frame.offset_m, abs=10e-9)
            assert user == pytest.approx(4e-6, abs=10e-9)
            # the board restarts: its counts start from 0 again, the zero is void
            await axis.stop()
            board.reset()
            await wait_for(lambda: board.sample_index < 50_000, "board restarted", 10.0)
            with pytest.raises(CommandRejected, match=r"position unknown|encoder"):
                for _ in range(50):  # the daemon sees the restart within a heartbeat or two
                    await axis.move(MoveParams(position_m=0.0))
                    await axis.stop()
            assert axis.status().position_m is None
