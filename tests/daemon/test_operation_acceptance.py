"""Issue 12's acceptance runs on the simulated board over the bus (slow): 20 moves, and a
minute of operation with drifting shear gains, learning on and off."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from piezo_ilc.service.axis.positioning import run_moves
from tests.daemon.operation_rig import (
    check_switches_while_walking,
    drifting_run,
    seed_ledger,
    window_figures,
)
from tests.rig import actuator, boards, daemon_config, running_daemon

pytestmark = pytest.mark.slow


@pytest.mark.timeout(300)
async def test_twenty_random_moves_land_hold_and_do_not_overshoot(tmp_path: Path) -> None:
    seed_ledger(tmp_path / "ledger.sqlite3")
    targets = [float(t) for t in np.random.default_rng(12).uniform(-50e-6, 50e-6, 20)]
    with boards(1) as (channel, _):
        config = daemon_config(tmp_path, [actuator("x", channel, operation={
            "min_position_m": -60e-6, "max_position_m": 60e-6})])
        async with running_daemon(config) as (daemon, _):
            outcomes = await run_moves(daemon.axes["x"], targets)
            updates = daemon.axes["x"].operation.updates_applied
    print(f"\n{'target um':>10} {'traj s':>7} {'settle s':>9} {'rms nm':>7} {'over nm':>8}")
    for o in outcomes:
        print(f"{o.target_m * 1e6:10.3f} {o.trajectory_s:7.2f} {o.settle_s:9.3f} "
              f"{o.final_rms_m * 1e9:7.2f} {o.overshoot_m * 1e9:8.1f}")
    worst = (max(o.final_rms_m for o in outcomes), max(o.settle_s for o in outcomes),
             max(o.overshoot_m for o in outcomes))
    print(f"worst: final RMS {worst[0] * 1e9:.2f} nm over 100 ms, settled {worst[1]:.3f} s "
          f"after the trajectory, overshoot {worst[2] * 1e9:.1f} nm; {updates} table updates "
          "while walking")
    assert all(o.in_position for o in outcomes)
    assert worst[0] <= 5e-9 and worst[1] <= 0.3 and worst[2] <= 20e-9


@pytest.mark.timeout(600)
async def test_a_drifting_minute_learning_on_follows_off_degrades(tmp_path: Path) -> None:
    on = await drifting_run(tmp_path / "on", learning=True)
    off = await drifting_run(tmp_path / "off", learning=False)
    figures = {}
    for run in (on, off):
        for steady in (True, False):
            figures[run.learning, steady] = window_figures(run, last_s=15.0, steady=steady)
        start = window_figures(run, first_s=15.0, steady=True)
        end_steady, end_all = figures[run.learning, True], figures[run.learning, False]
        print(f"\nlearning {'on ' if run.learning else 'off'}: {run.moves} moves, "
              f"{len(run.windows)} windows, {run.updates_applied} updates while walking; "
              f"forward windows, RMS(e_td) / floor: first 15 s {start.floor_ratio:.2f} "
              f"(steady), last 15 s {end_steady.floor_ratio:.2f} steady "
              f"({end_steady.rms_td_m * 1e9:.2f} nm, n={end_steady.count}), "
              f"{end_all.floor_ratio:.2f} all ({end_all.rms_td_m * 1e9:.2f} nm, "
              f"n={end_all.count})")
    ratio = figures[False, True].rms_td_m / figures[True, True].rms_td_m
    print(f"learning off ends {ratio:.2f}x worse than learning on (steady windows)")
    assert figures[True, True].floor_ratio <= 1.3
    assert ratio >= 2.0
    # every update went in while walking, at a cycle boundary, without a lost sample
    assert on.updates_applied >= 10 and on.samples_lost == 0
    assert len(on.switches) == on.updates_applied
    slowest = check_switches_while_walking(on.switches, on.board)
    print(f"slowest f_alpha at a switch: {slowest:.1f} Hz")
