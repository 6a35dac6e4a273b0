"""Operation on the simulated board over the virtual bus, through the daemon: the
figures of issue 12, printed (asserts nothing).

1. Moves to random targets within ±50 µm at up to 21 Hz, from learned tables, learning
   on: final error (RMS over a 100 ms hold), settling after the trajectory, overshoot.
2. A drifting run (the shear gains of the two groups drifting 1 %/min apart) with
   learning on and with it off: RMS(e_td) of the forward operation windows over the
   first and the last 15 s, against each window's own noise floor; updates applied
   while walking; the slowest f_alpha at a switch; samples lost.
3. Following-error halts: a mover jammed mid-move, repeated; from the first sample beyond
   the limit to the last sample at which alpha still advanced (board time).

Run: .venv/bin/python benchmarks/bench_operation.py [--moves N] [--seconds S] [--halts K]
The plant wrappers and window floors come from tests/daemon/operation_rig.py.
"""

from __future__ import annotations

import argparse
import asyncio
import logging
import os
import statistics
import sys
import tempfile
import time
from pathlib import Path


async def moves(count: int) -> None:
    import numpy as np

    from piezo_ilc.service.axis.positioning import outcome_lines, run_moves
    from tests.daemon.operation_rig import seed_ledger
    from tests.rig import actuator, boards, daemon_config, running_daemon

    with tempfile.TemporaryDirectory() as tmp, boards(1) as (channel, _):
        seed_ledger(Path(tmp) / "ledger.sqlite3")
        config = daemon_config(Path(tmp), [actuator("x", channel, operation={
            "min_position_m": -60e-6, "max_position_m": 60e-6})])
        targets = [float(t) for t in np.random.default_rng(12).uniform(-50e-6, 50e-6, count)]
        async with running_daemon(config) as (daemon, _):
            began = time.monotonic()
            outcomes = await run_moves(daemon.axes["x"], targets)
            wall = time.monotonic() - began
            updates = daemon.axes["x"].operation.updates_applied
    print(f"1. {count} moves within ±50 µm at up to 21 Hz, learned tables, learning on "
          f"({updates} table updates while walking, {wall:.1f} s):")
    for line in outcome_lines(outcomes):
        print("   " + line)


async def drift(seconds: float) -> None:
    from tests.daemon.operation_rig import (
        check_switches_while_walking,
        drifting_run,
        window_figures,
    )

    print(f"2. {seconds:.0f} s of random moves, shear gains drifting 1 %/min apart:")
    steady_end = {}
    for learning in (True, False):
        with tempfile.TemporaryDirectory() as tmp:
            run = await drifting_run(Path(tmp), learning=learning, seconds=seconds)
        first = window_figures(run, first_s=15.0, steady=True)
        last = window_figures(run, last_s=15.0, steady=True)
        last_all = window_figures(run, last_s=15.0)
        steady_end[learning] = last.rms_td_m
        slowest = (check_switches_while_walking(run.switches, run.board)
                   if run.switches else float("nan"))
        print(f"   learning {'on ' if learning else 'off'}: {run.moves} moves, "
              f"{len(run.windows)} windows, {run.updates_applied} updates while walking "
              f"(slowest f_alpha at a switch {slowest:.1f} Hz), {run.samples_lost} samples "
              "lost")
        print(f"     forward windows at a steady speed, RMS(e_td) / own floor: first 15 s "
              f"{first.floor_ratio:.2f} ({first.rms_td_m * 1e9:.2f} nm, n={first.count}), "
              f"last 15 s {last.floor_ratio:.2f} ({last.rms_td_m * 1e9:.2f} nm, "
              f"n={last.count}); all forward windows, last 15 s {last_all.floor_ratio:.2f} "
              f"({last_all.rms_td_m * 1e9:.2f} nm, n={last_all.count})")
    print(f"   learning off ends {steady_end[False] / steady_end[True]:.2f}x worse "
          "(steady forward windows, last 15 s)")


async def halts(count: int) -> None:
    import numpy as np

    from piezo_ilc.service.api.models import AxisState, MoveParams
    from piezo_ilc.sim_bus.plant import StepperPlant, load_actuator
    from tests.daemon.operation_rig import JammablePlant
    from tests.rig import actuator, boards, daemon_config, running_daemon, wait_for, wait_state

    latencies = []
    for _ in range(count):
        plants: list[JammablePlant] = []

        def factory(seed: int, plants: list[JammablePlant] = plants) -> JammablePlant:
            plants.append(JammablePlant(StepperPlant(load_actuator("default"), seed)))
            return plants[-1]

        with tempfile.TemporaryDirectory() as tmp, boards(
                1, plant=factory, keep_truth=True) as (channel, (board,)):
            config = daemon_config(Path(tmp), [actuator("x", channel, operation={
                "learning": False, "following_error_limit_m": 0.5e-6})])
            async with running_daemon(config) as (daemon, _):
                axis = daemon.axes["x"]
                await axis.move(MoveParams(position_m=50e-6))
                live = axis.live
                await wait_for(lambda live=live: live.position_m > 10e-6, "under way", 10.0)
                plants[-1].jam()
                await wait_state(axis, AxisState.FAULT, timeout_s=10.0)
                await asyncio.sleep(0.1)
                fault_at = axis.operation.last_fault_time_s
            seq, alpha_raw, _ = board.truth_arrays()
        moving = np.flatnonzero(np.diff(alpha_raw) != 0)
        halted_at = float(seq[moving[-1] + 1]) / 1e4
        assert fault_at is not None
        latencies.append(halted_at - fault_at)
    print(f"3. following-error halts ({count}): first sample beyond the limit -> board "
          f"halted: median {1e3 * statistics.median(latencies):.1f} ms, max "
          f"{1e3 * max(latencies):.1f} ms (requirement 100 ms)")


async def main_async(args: argparse.Namespace) -> None:
    await moves(args.moves)
    await drift(args.seconds)
    await halts(args.halts)
    print(f"load average at the end: {' '.join(f'{v:.2f}' for v in os.getloadavg())}")


def main() -> int:
    logging.basicConfig(level=logging.ERROR)  # the daemon's own warnings (a halt) are expected
    sys.path.insert(0, str(Path(__file__).resolve().parents[1]))  # tests/ and a checkout
    parser = argparse.ArgumentParser(description="operation figures (issue 12)")
    parser.add_argument("--moves", type=int, default=20)
    parser.add_argument("--seconds", type=float, default=60.0)
    parser.add_argument("--halts", type=int, default=5)
    asyncio.run(main_async(parser.parse_args()))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
