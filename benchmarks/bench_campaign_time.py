"""How much of a campaign's wall time is recorded data: the default 20-trial campaign
(1, 10, 21, 17 Hz) on the simulated board over the virtual bus, through the daemon.

Walking through (settle_s = 0, the default): every trial is a window of whole cycles
starting where the new tables took over; the board keeps walking while the previous
trial is learned from, committed and its tables uploaded, and switches banks at an angle
the host names, just ahead. For comparison the same campaign stop-and-go (settle_s =
0.2: the board stands between trials, as before).

Printed: recorded time (first to last sample of every trial), wall time (start command
to campaign finished), their ratio, and where the rest went (learning + commit, uploads,
the wait for each switch to take over; the first trial's lead-in from standing, half a
cycle at 1 Hz, is part of the rest). Asserts nothing.

Run: .venv/bin/python benchmarks/bench_campaign_time.py [--trials N] [--stop-and-go]
"""

from __future__ import annotations

import argparse
import asyncio
import os
import statistics
import sys
import tempfile
import time
import uuid
from pathlib import Path
from typing import Any

import can


async def run_campaign(trials: int, settle_s: float, worker: str) -> dict[str, Any]:
    from piezo_ilc.service.api.models import AxisState
    from piezo_ilc.service.config import config_from_mapping
    from piezo_ilc.service.daemon import Daemon
    from piezo_ilc.sim_bus.board import SimulatedBoard

    channel = f"bench-campaign-{uuid.uuid4().hex[:8]}"
    with tempfile.TemporaryDirectory() as tmp:
        config = config_from_mapping({
            "ledger": {"path": str(Path(tmp) / "ledger.sqlite3")},
            "zenoh_enabled": False,
            "log_level": "WARNING",
            "learning_worker": worker,
            "actuators": [{
                "name": "x", "node_id": 1, "fd": True,
                "bus": {"interface": "virtual", "channel": channel, "fd": True},
                "campaign": {"trials": trials, "settle_s": settle_s},
            }],
        }, source="bench")
        bus = can.Bus(interface="virtual", channel=channel)
        board = SimulatedBoard(bus, node_id=1, fd=True, seed=0)
        board.start()
        daemon = Daemon(config)
        try:
            await daemon.start()
            axis = daemon.axes["x"]
            began = time.monotonic()
            await axis.start()
            while axis.state is not AxisState.IDLE or axis.task_running:
                if axis.state in (AxisState.FAULT, AxisState.PAUSED, AxisState.STOPPED):
                    raise RuntimeError(f"campaign ended in {axis.state}: {axis.reason}")
                await asyncio.sleep(0.05)
            command_wall = time.monotonic() - began
            timing = axis.campaign_timing
            lost = board.telemetry_samples_dropped
        finally:
            await daemon.stop()
            board.stop()
            bus.shutdown()
    return {"timing": timing, "command_wall_s": command_wall, "dropped": lost}


def _mean_ms(values: list[float]) -> float:
    return 1e3 * statistics.fmean(values) if values else 0.0


def report(label: str, result: dict[str, Any]) -> None:
    timing = result["timing"]
    wall = timing.wall_s
    recorded = timing.recorded_s
    gaps = len(timing.learning_s)
    print(f"{label}:")
    print(f"  recorded {recorded:.2f} s of trial data in {wall:.2f} s "
          f"(start command to finished {result['command_wall_s']:.2f} s): "
          f"{recorded / wall:.1%}")
    print(f"  not recorded: {wall - recorded:.2f} s, {1e3 * (wall - recorded) / max(1, gaps):.0f} "
          f"ms per trial; between trials (means): learn and judge "
          f"{_mean_ms(timing.learn_s):.0f} ms, then the ledger commit "
          f"{_mean_ms(timing.commit_s):.0f} ms while the tables upload "
          f"{_mean_ms(timing.uploads_s):.0f} ms and the switch takes over on the board "
          f"{_mean_ms(timing.boundary_waits_s):.0f} ms "
          f"({len(timing.boundary_waits_s)} switches while walking)")
    print(f"  load average at the end: {' '.join(f'{v:.2f}' for v in os.getloadavg())}")
    waits = sum(timing.boundary_waits_s)
    print(f"  waiting for switches to take over: {waits:.2f} s ({waits / wall:.1%} of the wall "
          "time)")


async def main_async(args: argparse.Namespace) -> None:
    walk = await run_campaign(args.trials, 0.0, args.worker)
    report(f"walking through (settle_s = 0), {args.trials} trials", walk)
    if args.stop_and_go:
        stop = await run_campaign(args.trials, 0.2, args.worker)
        report(f"stop-and-go (settle_s = 0.2), {args.trials} trials", stop)
        fractions = [r["timing"].recorded_s / r["timing"].wall_s for r in (walk, stop)]
        print(f"recorded fraction, walking / stop-and-go: {fractions[0] / fractions[1]:.2f}")


def main() -> int:
    sys.path.insert(0, str(Path(__file__).resolve().parents[1]))  # a plain checkout
    parser = argparse.ArgumentParser(description="campaign recorded time / wall time")
    parser.add_argument("--trials", type=int, default=20)
    parser.add_argument("--worker", default="process", choices=("process", "thread"))
    parser.add_argument("--stop-and-go", action="store_true",
                        help="also run the campaign stop-and-go (settle_s = 0.2)")
    asyncio.run(main_async(parser.parse_args()))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
