"""Bus benchmark (measures and prints; asserts nothing about time).

1. Telemetry decode throughput: numpy batch decoder vs per-frame cantools, samples/s.
2. A full table upload (4 x 4096 int16) at 1 Mbit/s classic and 1/5 Mbit/s FD: frames
   on the bus (both directions, as sniffed), the bus time they take, and how long the
   heartbeat that confirms the board's ACCEPTED takes.
3. Sustained telemetry in real time on the virtual bus: FD at 10 kHz, classic at 1 kHz.
4. E-stop latency: BoardClient.estop_now() while the client streams FD telemetry and
   uploads a table: call -> ESTOP frame on the bus (sniffed), call -> acknowledgement.

Run: .venv/bin/python benchmarks/bench_bus.py [--seconds 10]
"""

from __future__ import annotations

import argparse
import asyncio
import contextlib
import logging
import sys
import time
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import can
import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from piezo_ilc.drivers.bus import CanTransport
from piezo_ilc.drivers.client import BoardClient
from piezo_ilc.drivers.protocol import codec, telemetry
from piezo_ilc.drivers.protocol.busload import frame_time_s
from piezo_ilc.drivers.protocol.constants import SAMPLE_RATE_HZ
from piezo_ilc.sim_bus.board import SimulatedBoard
from piezo_ilc.sim_bus.board_plant import TableFollowingPlant


def bench_decode(samples: int = 200_000) -> None:
    print("== telemetry decode throughput ==")
    rng = np.random.default_rng(0)
    seq = np.arange(samples, dtype=np.int64)
    alpha = rng.integers(0, 2**24, samples)
    counts = rng.integers(-(2**23), 2**23, samples)
    for name, frames, message in (
        ("classic", telemetry.encode_classic(seq, alpha, counts), "TELEMETRY"),
        ("fd", telemetry.encode_fd(0, alpha, counts), "TELEMETRY_FD"),
    ):
        decode = telemetry.decode_classic if name == "classic" else telemetry.decode_fd
        start = time.perf_counter()
        raw = decode(frames)
        batch_s = time.perf_counter() - start
        subset = frames[:5000]
        db_message = codec.database().get_message_by_name(message)
        start = time.perf_counter()
        for frame in subset:
            db_message.decode(frame, scaling=False)
        cantools_s = (time.perf_counter() - start) * len(frames) / len(subset)
        batch_rate, cantools_rate = len(raw) / batch_s, len(raw) / cantools_s
        print(f"{name:8s} {len(frames):7d} frames {len(raw):7d} samples: numpy batch "
              f"{batch_rate / 1e6:7.2f} M samples/s, cantools per frame "
              f"{cantools_rate / 1e3:7.1f} k samples/s, ratio {batch_rate / cantools_rate:6.0f}x")


class _Sniffer(can.Listener):
    def __init__(self) -> None:
        self.frames: list[can.Message] = []

    def on_message_received(self, msg: can.Message) -> None:
        self.frames.append(msg)


@contextlib.contextmanager
def _bench_bus(channel: str, fd: bool, plant: Any) -> Iterator[tuple[SimulatedBoard,
                                                                       CanTransport, _Sniffer]]:
    """A simulated board, the host's transport and a sniffer on one virtual bus."""
    board_bus = can.Bus(interface="virtual", channel=channel)
    board = SimulatedBoard(board_bus, 1, plant, fd=fd)
    board.start()
    sniffer_bus = can.Bus(interface="virtual", channel=channel)
    sniffer = _Sniffer()
    notifier = can.Notifier(sniffer_bus, [sniffer])
    transport = CanTransport(can.Bus(interface="virtual", channel=channel), owns_bus=True)
    try:
        yield board, transport, sniffer
    finally:
        transport.close()
        notifier.stop()
        sniffer_bus.shutdown()
        board.stop()
        board_bus.shutdown()


def _ideal(_seed: int) -> TableFollowingPlant:
    return TableFollowingPlant()


async def _upload(fd: bool) -> None:
    codes = np.random.default_rng(1).integers(-30000, 30000, (4, 4096)).astype(np.int16)
    with _bench_bus(f"bench-upload-{fd}", fd, _ideal) as (_board, transport, sniffer):
        async with BoardClient(transport, 1, fd=fd) as client:
            sniffer.frames.clear()
            result = await client.upload_table(codes, bank=1)
            await asyncio.sleep(0.05)
        isotp = [m for m in sniffer.frames if (m.arbitration_id & 0x7C0) == 0x600]
        host = [m for m in isotp if m.arbitration_id & 0x7F0 in (0x600, 0x620)]
        board_fc = [m for m in isotp if m.arbitration_id & 0x7F0 in (0x610, 0x630)]
        nominal = sum(frame_time_s(len(m.data), fd=m.is_fd) for m in isotp)
        worst = sum(frame_time_s(len(m.data), fd=m.is_fd, worst_case=True) for m in isotp)
        label = "FD 1/5 Mbit/s" if fd else "classic 1 Mbit/s"
        print(f"{label:17s}: {len(host)} frames host->board (client counted "
              f"{result.frames_sent}), {len(board_fc)} flow-control frames back, payload "
              f"{8 * 4096 + 20} B; bus time {nominal * 1e3:.1f} ms nominal, "
              f"{worst * 1e3:.1f} ms worst-case stuffing; wall {result.duration_s * 1e3:.0f} ms "
              f"to the confirming heartbeat, of which ACCEPTED -> heartbeat "
              f"{result.confirm_s * 1e3:.1f} ms")


async def _sustained(fd: bool, seconds: float) -> None:
    from tests.bus.conftest import reference_codes

    # the physics plant (plant None: the default actuator)
    with _bench_bus(f"bench-sustained-{fd}", fd, None) as (board, transport, _sniffer):
        async with BoardClient(transport, 1, fd=fd) as client:
            result = await client.upload_table(reference_codes(), bank=0)
            await client.select_banks(result.bank, result.bank)
            await client.enable()
            client.set_step_frequency(10.0)
            received = 0
            first: float | None = None
            last = 0.0
            wall_start = time.perf_counter()
            sub = client.telemetry()
            async for batch in sub:
                received += len(batch)
                first = batch.time_s[0] if first is None else first
                last = batch.time_s[-1]
                if time.perf_counter() - wall_start >= seconds:
                    break
            sub.close()
            wall = time.perf_counter() - wall_start
            stats = client.stats
            await client.stop()
        board_span = last - (first or 0.0)
        expected = SAMPLE_RATE_HZ if fd else SAMPLE_RATE_HZ // 10
        print(f"{'FD' if fd else 'classic':8s}: {received} samples in {wall:.2f} s wall "
              f"({received / wall:,.0f}/s, nominal {expected:,}/s), board clock span "
              f"{board_span:.2f} s (real-time factor {board_span / wall:.3f}), lost "
              f"{stats.samples_lost}, malformed {stats.malformed_frames}, board overruns "
              f"{board.overruns}, board send errors {board.send_errors}")


async def _estop_latency(rounds: int) -> None:
    codes = np.random.default_rng(2).integers(-30000, 30000, (4, 4096)).astype(np.int16)
    to_bus: list[float] = []
    to_ack: list[float] = []
    with _bench_bus("bench-estop", True, _ideal) as (_board, transport, sniffer):
        async with BoardClient(transport, 1, fd=True) as client:
            await client.upload_table(codes, bank=0)
            await client.select_banks(0, 0)

            async def stream() -> None:
                with contextlib.suppress(Exception):
                    async for _ in client.telemetry():
                        pass

            for _ in range(rounds):
                await client.enable()
                client.set_step_frequency(10.0)
                streaming = asyncio.create_task(stream())
                uploading = asyncio.create_task(client.upload_table(codes, bank=1))
                await asyncio.sleep(0.02 + 0.08 * np.random.default_rng(len(to_bus)).random())
                sniffer.frames.clear()
                called = time.time()
                ack = client.estop_now()
                await ack
                acked = time.time()
                for task in (uploading, streaming):
                    task.cancel()
                    with contextlib.suppress(BaseException):
                        await task
                estop = [m for m in list(sniffer.frames) if m.arbitration_id == 0x101]
                to_bus.append(estop[0].timestamp - called)
                to_ack.append(acked - called)
                await client.clear_fault()
                await asyncio.sleep(0.1)  # the latch cleared in a heartbeat
    bus_ms, ack_ms = np.array(to_bus) * 1e3, np.array(to_ack) * 1e3
    print(f"{rounds} e-stops while uploading 4 x 4096 and streaming FD telemetry: call -> "
          f"ESTOP on the bus median {np.median(bus_ms):.3f} ms, p95 "
          f"{np.percentile(bus_ms, 95):.3f} ms, max {bus_ms.max():.3f} ms; call -> ack "
          f"median {np.median(ack_ms):.1f} ms, max {ack_ms.max():.1f} ms (board tick 10 ms)")


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--seconds", type=float, default=10.0,
                        help="duration of each sustained-telemetry run")
    parser.add_argument("--estops", type=int, default=30,
                        help="e-stops measured in the latency run")
    args = parser.parse_args()
    logging.basicConfig(level=logging.ERROR)  # the client's e-stop warnings are expected here
    bench_decode()
    print("== full table upload (4 x 4096 int16) ==")
    asyncio.run(_upload(False))
    asyncio.run(_upload(True))
    print("== sustained telemetry, real time, virtual bus ==")
    asyncio.run(_sustained(True, args.seconds))
    asyncio.run(_sustained(False, args.seconds))
    print("== e-stop latency (estop_now) ==")
    asyncio.run(_estop_latency(args.estops))
    return 0


if __name__ == "__main__":
    sys.exit(main())
