"""Board-timed motion (protocol v3) on a quiet machine and under the load generator: the
figures of the board-timed-motion issue, printed (asserts nothing).

For each condition (quiet; ``tests.load.busy_load``: 2 x cores busy processes at the
daemon's priority), on the simulated board over the in-process virtual bus, through the
daemon, from learned tables:

1. N random moves within ±50 µm at up to 21 Hz: final error (RMS over a 100 ms hold),
   overshoot, settling after the trajectory ends, faults, board underruns and host
   timeouts (the board's own counters), the lead the queue kept (min / median) and the
   largest gap between two runs of the host's feeder (the host stall it absorbed).
2. A host stall longer than the lead: the daemon's event loop blocked for 1 s mid-jog;
   the board's controlled stop (its cause, the deceleration measured on its telemetry, the
   largest α step across it: no jump), the axis status, and a move after it.
3. The paper's 20-trial campaign (1, 10, 21, 17 Hz), walking through: RMS(e) and
   RMS(e_td) over their noise floors at each f at the end, the board's controlled stops,
   windows refused for them and windows learned across one (from the ledger's raw samples
   against the board's own record of its stops), duty (recorded / wall).
4. E-stop mid-move: the query's time to the ESTOP frame on the bus (the virtual bus's own
   time stamp of the frame, taken as it is sent: a listener thread's wake-up is not in it).
5. The same over Zenoh: a client's ``estop`` query on loopback TCP to the frame.

Run: .venv/bin/python benchmarks/bench_board_timed.py [--moves N] [--load N|0] [--quiet-only]
"""

from __future__ import annotations

import argparse
import asyncio
import logging
import math
import statistics
import sys
import tempfile
import time
from pathlib import Path


async def moves(count: int, label: str) -> None:
    import numpy as np

    from piezo_ilc.service.axis.positioning import outcome_lines, run_moves
    from tests.daemon.operation_rig import seed_ledger
    from tests.load import load_average
    from tests.rig import actuator, boards, daemon_config, running_daemon

    with tempfile.TemporaryDirectory() as tmp, boards(1) as (channel, (board,)):
        seed_ledger(Path(tmp) / "ledger.sqlite3")
        config = daemon_config(Path(tmp), [actuator("x", channel, operation={
            "min_position_m": -60e-6, "max_position_m": 60e-6})])
        targets = [float(t) for t in np.random.default_rng(12).uniform(-50e-6, 50e-6, count)]
        async with running_daemon(config) as (daemon, _):
            axis = daemon.axes["x"]
            began = time.monotonic()
            outcomes = await run_moves(axis, targets)
            wall = time.monotonic() - began
            client = axis.board.session.client  # type: ignore[union-attr]
            stats = client.motion_stats
            leads = sorted(stats.margins or [])
            faults = axis.state.value
    print(f"1. [{label}] {count} moves within ±50 µm at up to 21 Hz, learned tables "
          f"({wall:.1f} s wall, load average {load_average():.1f}):")
    for line in outcome_lines(outcomes):
        print("   " + line)
    missed = sum(1 for o in outcomes if not o.in_position)
    median_lead = statistics.median(leads) if leads else math.nan
    print(f"   axis state at the end {faults}; not in position {missed}; board underruns "
          f"{board.underruns}, host timeouts {board.watchdog_trips}, segments refused "
          f"{board.segments_refused}")
    print(f"   lead of each segment when sent (its start - the board's clock): min "
          f"{1e3 * (leads[0] if leads else math.nan):.0f} ms, median {1e3 * median_lead:.0f} "
          f"ms; largest host gap absorbed "
          f"{1e3 * stats.max_gap_s:.0f} ms (feeder period 50 ms)")


async def stall(label: str) -> None:
    import numpy as np

    from piezo_ilc.service.api.models import JogParams
    from piezo_ilc.service.axis.positioning import run_moves
    from tests.daemon.operation_rig import seed_ledger
    from tests.rig import actuator, boards, daemon_config, running_daemon, wait_for

    with tempfile.TemporaryDirectory() as tmp, boards(1, keep_truth=True) as (channel, (b,)):
        seed_ledger(Path(tmp) / "ledger.sqlite3")
        config = daemon_config(Path(tmp), [actuator("x", channel, operation={
            "min_position_m": -200e-6, "max_position_m": 200e-6})])
        async with running_daemon(config) as (daemon, _):
            axis = daemon.axes["x"]
            await axis.jog(JogParams(velocity_m_per_s=20e-6))
            await wait_for(lambda: b.step_frequency_hz > 5.0, "jogging", 10.0)
            await asyncio.sleep(0.3)
            time.sleep(1.0)  # noqa: ASYNC251 (the host stall under test: the loop blocked)
            await wait_for(lambda: bool(b.controlled_stops), "board's own stop", 5.0)
            await asyncio.sleep(0.5)
            status = axis.status()
            tick, cause = b.controlled_stops[-1]
            seq, alpha_raw, _ = b.truth_arrays()
            alpha = alpha_raw * (2 * math.pi / 65536)
            f = np.diff(alpha) / (2 * math.pi) * 1e4
            k = int(np.searchsorted(seq, tick))
            ramp = f[k:k + 2000]
            moving = ramp[np.abs(ramp) > 0.05]
            decel = (float(moving[0] - moving[-1]) / (moving.size / 1e4)) if moving.size > 10 \
                else math.nan
            after = await run_moves(axis, [0.0])
    print(f"2. [{label}] host stall of 1 s mid-jog (lead 250 ms): board "
          f"stopped on its own: {cause}; deceleration on its telemetry {decel:.0f} Hz/s "
          f"(configured 200); largest alpha step per sample "
          f"{float(np.max(np.abs(np.diff(alpha)))):.4f} rad (21 Hz: 0.0132)")
    print(f"   status after it: state {status.state.value}, reason {status.reason!r}")
    print(f"   a move to 0 after it: in position {after[0].in_position}, final RMS "
          f"{after[0].final_rms_m * 1e9:.2f} nm")



async def campaign(label: str) -> None:
    from piezo_ilc.service.api.models import AxisState
    from piezo_ilc.service.experiments.analysis import noise_floors
    from piezo_ilc.service.ledger import Ledger, WindowKind
    from piezo_ilc.sim_bus.plant import load_actuator
    from tests.rig import boards, daemon_config, running_daemon, wait_state

    with tempfile.TemporaryDirectory() as tmp, boards(1, seed=3) as (channel, (b,)):
        config = daemon_config(Path(tmp), [{
            "name": "x", "node_id": 1, "fd": True, "autostart": True,
            "bus": {"interface": "virtual", "channel": channel, "fd": True}}])
        async with running_daemon(config) as (daemon, recorder):
            axis = daemon.axes["x"]
            await wait_state(axis, AxisState.IDLE, AxisState.FAULT, AxisState.PAUSED,
                             timeout_s=600.0)
            state, reason = axis.state.value, axis.reason
            timing = axis.campaign_timing
            refused_for_stops = axis.operation._books.interrupted_windows
        stops = [tick / 1e4 for tick, _ in b.controlled_stops]
        ledger = Ledger(Path(tmp) / "ledger.sqlite3", read_only=True)
        try:
            rows = ledger.trial_rows("x", 100, WindowKind.CAMPAIGN)
            across = 0
            for row in rows:
                raw = ledger.raw_samples(row.id)
                if raw is None or not row.update_applied:
                    continue
                t0, t1 = float(raw.time_s[0]), float(raw.time_s[-1])
                across += any(t0 <= t <= t1 for t in stops)
        finally:
            ledger.close()
    trials = recorder.trials_of("x")
    params = load_actuator("default")
    print(f"3. [{label}] the 20-trial campaign: ended {state} ({reason}); duty "
          f"{timing.recorded_s:.1f} s recorded in {timing.wall_s:.1f} s = "
          f"{timing.recorded_s / timing.wall_s:.1%}")
    lags = sorted(timing.switch_lags_s)
    print(f"   between windows: {len(timing.uploads_ahead_s)} next tables uploaded during a "
          f"trial, {len(timing.updated_switches_s)} switched again after the update; window "
          f"end -> next tables running (board time) median "
          f"{1e3 * statistics.median(lags) if lags else math.nan:.0f} ms, max "
          f"{1e3 * lags[-1] if lags else math.nan:.0f} ms, sum {sum(lags):.2f} s")
    print(f"   board's own stops {len(stops)}, windows refused for them "
          f"{refused_for_stops}, windows learned across one {across}")
    print("   f[Hz]  RMS(e)/floor  RMS(e_td)/floor  (the last visit of each)")
    for t in trials[-4:]:
        if t.metrics is None:
            continue
        floors = noise_floors(params, t.mean_step_frequency_hz, t.samples_received / 1e4,
                              seed=11)
        print(f"   {t.mean_step_frequency_hz:5.1f}  {t.metrics.rms_error_m / floors.error:12.2f}"
              f"  {t.metrics.rms_trend_deviation_m / floors.trend_deviation:15.3f}")


async def estop(label: str, count: int) -> None:
    import can

    from piezo_ilc.drivers.protocol.constants import COMMAND_ID, Command, split_id
    from piezo_ilc.service.api.models import MoveParams
    from tests.daemon.operation_rig import seed_ledger
    from tests.rig import actuator, boards, daemon_config, running_daemon, wait_for

    latencies = []
    for _ in range(count):
        with tempfile.TemporaryDirectory() as tmp, boards(1) as (channel, (b,)):
            seed_ledger(Path(tmp) / "ledger.sqlite3")
            config = daemon_config(Path(tmp), [actuator("x", channel, operation={
                "min_position_m": -60e-6, "max_position_m": 60e-6})])
            seen: list[float] = []
            listener = can.Bus(interface="virtual", channel=channel)

            def on_frame(msg: can.Message, seen: list[float] = seen) -> None:
                base, _ = split_id(msg.arbitration_id)
                if base == COMMAND_ID and msg.data and msg.data[0] == Command.ESTOP:
                    seen.append(msg.timestamp)  # the virtual bus stamps it as it is sent

            notifier = can.Notifier(listener, [on_frame], timeout=0.01)
            try:
                async with running_daemon(config) as (daemon, _):
                    axis = daemon.axes["x"]
                    await axis.move(MoveParams(position_m=50e-6))
                    await wait_for(lambda b=b: b.step_frequency_hz > 10.0, "walking", 10.0)
                    asked = time.time()
                    await axis.estop()
                    await wait_for(lambda seen=seen: bool(seen), "ESTOP on the bus", 5.0)
                    latencies.append(seen[0] - asked)
            finally:
                notifier.stop()
                listener.shutdown()
    print(f"4. [{label}] e-stop mid-move, query -> ESTOP frame on the bus ({count} runs): "
          f"median {1e3 * statistics.median(latencies):.2f} ms, max "
          f"{1e3 * max(latencies):.2f} ms (requirement 20 ms)")


async def estop_over_zenoh(label: str, count: int) -> None:
    """The operator's path: an ``estop`` query from a Zenoh client (loopback TCP) to the
    daemon's surface, mid-move, to the ESTOP frame on the bus (the virtual bus's own time
    stamp as the frame is sent, against ``time.time()`` just before the client's get)."""
    import can

    from piezo_ilc.drivers.protocol.constants import COMMAND_ID, Command, split_id
    from piezo_ilc.service.api.models import MoveParams
    from piezo_ilc.service.zenoh_api.client import OperatorClient
    from piezo_ilc.service.zenoh_api.server import OperatorSurface
    from piezo_ilc.service.zenoh_api.settings import ZenohSettings
    from tests.conftest import free_tcp_port
    from tests.daemon.operation_rig import seed_ledger
    from tests.rig import actuator, boards, daemon_config, running_daemon, wait_for

    from_get, from_arrival = [], []
    for _ in range(count):
        port = free_tcp_port()
        with tempfile.TemporaryDirectory() as tmp, boards(1) as (channel, (b,)):
            seed_ledger(Path(tmp) / "ledger.sqlite3")
            config = daemon_config(Path(tmp), [actuator("x", channel, operation={
                "min_position_m": -60e-6, "max_position_m": 60e-6})])
            seen: list[tuple[float, float]] = []
            listener = can.Bus(interface="virtual", channel=channel)

            def on_frame(msg: can.Message, seen: list[tuple[float, float]] = seen) -> None:
                base, _ = split_id(msg.arbitration_id)
                if base == COMMAND_ID and msg.data and msg.data[0] == Command.ESTOP:
                    seen.append((msg.timestamp, time.perf_counter()))

            notifier = can.Notifier(listener, [on_frame], timeout=0.01)
            try:
                async with running_daemon(config) as (daemon, _):
                    surface = OperatorSurface(daemon.axes, ZenohSettings(
                        listen=[f"tcp/127.0.0.1:{port}"]))
                    await surface.start()
                    client = await asyncio.to_thread(OperatorClient, ZenohSettings(
                        connect=[f"tcp/127.0.0.1:{port}"], listen=[]))
                    try:
                        axis = daemon.axes["x"]
                        await axis.move(MoveParams(position_m=50e-6))
                        await wait_for(lambda b=b: b.step_frequency_hz > 10.0, "walking", 10.0)

                        def ask(client: OperatorClient = client) -> float:
                            asked = time.time()
                            client.command("x", "estop")
                            return asked

                        asked = await asyncio.to_thread(ask)
                        await wait_for(lambda seen=seen: bool(seen), "ESTOP on the bus", 5.0)
                        from_get.append(seen[0][0] - asked)
                        [dispatch] = list(surface.estop_dispatches)
                        # the listener thread's wake-up is in this one (an upper bound)
                        from_arrival.append(seen[0][1] - dispatch.arrived_s)
                    finally:
                        await asyncio.to_thread(client.close)
                        await surface.close()
            finally:
                notifier.stop()
                listener.shutdown()
    print(f"5. [{label}] e-stop over Zenoh mid-move ({count} runs): client's query -> ESTOP "
          f"frame on the bus median {1e3 * statistics.median(from_get):.2f} ms, max "
          f"{1e3 * max(from_get):.2f} ms; the query's arrival at the daemon -> frame seen "
          f"median {1e3 * statistics.median(from_arrival):.2f} ms, max "
          f"{1e3 * max(from_arrival):.2f} ms (requirement 20 ms)")


async def condition(args: argparse.Namespace, label: str) -> None:
    await moves(args.moves, label)
    await stall(label)
    if not args.no_campaign:
        await campaign(label)
    await estop(label, args.estops)
    await estop_over_zenoh(label, args.estops)


def main() -> int:
    logging.basicConfig(level=logging.ERROR)  # the daemon's warnings (the stall) are expected
    sys.path.insert(0, str(Path(__file__).resolve().parents[1]))  # tests/ and a checkout
    from tests.load import busy_load, default_processes, load_average

    parser = argparse.ArgumentParser(description="board-timed motion figures")
    parser.add_argument("--moves", type=int, default=20)
    parser.add_argument("--estops", type=int, default=5)
    parser.add_argument("--load", type=int, default=default_processes(),
                        help="busy processes of the loaded run (default 2 x cores)")
    parser.add_argument("--quiet-only", action="store_true")
    parser.add_argument("--no-campaign", action="store_true")
    parser.add_argument("--loaded-only", action="store_true")
    args = parser.parse_args()
    if not args.loaded_only:
        asyncio.run(condition(args, "quiet"))
    if not args.quiet_only:
        with busy_load(args.load) as n:
            time.sleep(5.0)  # let the load average climb
            asyncio.run(condition(args, f"load: {n} busy processes"))
            print(f"load average at the end: {load_average():.2f}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
