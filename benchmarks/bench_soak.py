"""Soak: a daemon that runs for months must not grow. Random valid moves, jogs and holds
through the axis's public commands, learning in operation on, against a simulated board on
a virtual CAN bus, all in this process; after a warm-up, the process's RSS and the
ledger (rows, file size) are sampled, and their growth per hour is printed: the slope of
a least-squares line through the samples after the warm-up, extrapolated to an hour.

Issue 18 measured 9-16 KiB/s of RSS growth over 3 minutes; the target is at most
1 MiB per hour after warm-up, and ledger rows bounded by the retention (the soak runs
with a small one so that the bound is reached).

What the figures include: everything in this process, the simulated board and python-can's
virtual bus too (a test double is allowed to keep its logs only where they are opt-in:
``SimulatedBoard(keep_truth=False)``, the default, here). tracemalloc's view of Python
allocations is printed beside RSS (``--tracemalloc``; it slows the loop), so native growth
(numpy, SQLite, malloc arenas of the worker threads) shows as the difference.

Run: ``.venv/bin/python benchmarks/bench_soak.py [--minutes 30] [--warmup-s 60]``.
"""

from __future__ import annotations

import argparse
import asyncio
import contextlib
import ctypes
import os
import random
import sqlite3
import sys
import tempfile
import threading
import time
import tracemalloc
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from piezo_ilc.service.api.models import (
    AxisState,
    JogParams,
    MoveParams,
    StatusPayload,
    TelemetryPayload,
    TrialPayload,
    WaveformPayload,
)
from piezo_ilc.service.axis import Axis
from piezo_ilc.service.daemon import Daemon
from piezo_ilc.service.errors import CommandRejected
from piezo_ilc.service.ledger import ledger as ledger_module
from tests.daemon.operation_rig import seed_ledger
from tests.rig import actuator, boards, daemon_config

LIMIT_M = 40e-6  # the soak's travel: well inside the soft limits below
SOFT_LIMIT_M = 60e-6
SAMPLE_PERIOD_S = 5.0  # RSS and ledger sampled this often
COMMAND_PERIOD_S = (0.3, 1.5)  # a random command every this many seconds
TRIAL_RETENTION = 8  # small, so that even a short soak reaches the bound
STATE_RETENTION = 8
PAGE_BYTES = os.sysconf("SC_PAGE_SIZE")
HOUR_S = 3600.0


class CountingObserver:
    """Counts payloads (keeping none: a Recorder would be the leak)."""

    def __init__(self) -> None:
        self.counts = {"status": 0, "trial": 0, "waveform": 0, "telemetry": 0}

    def on_status(self, payload: StatusPayload) -> None:
        self.counts["status"] += 1

    def on_trial(self, payload: TrialPayload) -> None:
        self.counts["trial"] += 1

    def on_waveform(self, payload: WaveformPayload) -> None:
        self.counts["waveform"] += 1

    def on_telemetry(self, payload: TelemetryPayload) -> None:
        self.counts["telemetry"] += 1


def rss_bytes() -> int:
    """Resident set size of this process (Linux /proc/self/statm)."""
    with open("/proc/self/statm", encoding="ascii") as statm:
        return int(statm.read().split()[1]) * PAGE_BYTES


def release_free_heap() -> None:
    """glibc's malloc_trim(0): return freed heap pages to the OS, so RSS measures what
    is held, not what the allocator keeps cached (no-op elsewhere)."""
    with contextlib.suppress(OSError, AttributeError):
        ctypes.CDLL("libc.so.6").malloc_trim(0)


def ledger_rows(path: Path) -> dict[str, int]:
    with sqlite3.connect(f"file:{path}?mode=ro", uri=True) as conn:
        return {table: int(conn.execute(f"SELECT COUNT(*) FROM {table}").fetchone()[0])
                for table in ("trials", "learned_states", "table_sets", "raw_samples")}


def ledger_bytes(path: Path) -> int:
    return sum(p.stat().st_size for p in path.parent.glob(path.name + "*") if p.is_file())


@dataclass
class Sample:
    t_s: float
    rss: int
    python: int | None
    ledger_bytes: int
    rows: dict[str, int]
    threads: int = 0


@dataclass
class SoakFigures:
    duration_s: float
    warmup_s: float
    commands: int
    refused: int
    samples: list[Sample] = field(default_factory=list)
    observed: dict[str, int] = field(default_factory=dict)

    def _slope_per_hour(self, values: list[float]) -> float:
        after = [s for s in self.samples if s.t_s >= self.warmup_s]
        if len(after) < 3:
            return float("nan")
        t = np.array([s.t_s for s in after])
        slope = np.polyfit(t, np.array(values[-len(after):], dtype=float), 1)[0]
        return float(slope) * HOUR_S

    @property
    def rss_mib_per_hour(self) -> float:
        return self._slope_per_hour([s.rss for s in self.samples]) / 2**20

    @property
    def python_mib_per_hour(self) -> float:
        if any(s.python is None for s in self.samples):
            return float("nan")
        return self._slope_per_hour([float(s.python or 0) for s in self.samples]) / 2**20

    @property
    def ledger_mib_per_hour(self) -> float:
        return self._slope_per_hour([s.ledger_bytes for s in self.samples]) / 2**20

    def rows_per_hour(self, table: str) -> float:
        return self._slope_per_hour([s.rows[table] for s in self.samples])

    def lines(self) -> list[str]:
        first, last = self.samples[0], self.samples[-1]
        after = [s for s in self.samples if s.t_s >= self.warmup_s]
        series = " ".join(f"{s.rss / 2**20:.1f}" for s in self.samples)
        lines = [
            f"soak: {self.duration_s:.0f} s ({self.warmup_s:.0f} s warm-up), "
            f"{self.commands} commands ({self.refused} refused), payloads {self.observed}",
            f"RSS {first.rss / 2**20:.1f} -> {last.rss / 2**20:.1f} MiB; after warm-up "
            f"{after[0].rss / 2**20:.1f} -> {after[-1].rss / 2**20:.1f} MiB; slope "
            f"{self.rss_mib_per_hour:+.2f} MiB/h ({self.rss_mib_per_hour * 1024 / HOUR_S:+.2f}"
            " KiB/s)",
            f"RSS every {SAMPLE_PERIOD_S:g} s [MiB]: {series}",
            f"threads: {first.threads} -> {last.threads}",
        ]
        if not np.isnan(self.python_mib_per_hour):
            lines.append(f"Python allocations (tracemalloc) slope "
                         f"{self.python_mib_per_hour:+.2f} MiB/h")
        lines.append(
            f"ledger {last.ledger_bytes / 2**20:.2f} MiB, slope "
            f"{self.ledger_mib_per_hour:+.2f} MiB/h; rows {last.rows} (retention "
            f"{TRIAL_RETENTION} trials per kind, {STATE_RETENTION} states); rows/h after "
            f"warm-up: " + ", ".join(f"{t} {self.rows_per_hour(t):+.0f}" for t in last.rows))
        return lines


async def _random_commands(axis: Axis, rng: random.Random, figures: SoakFigures) -> None:
    """Moves, jogs and holds at random, as an operator's client would send them."""
    while True:
        await asyncio.sleep(rng.uniform(*COMMAND_PERIOD_S))
        choice = rng.random()
        position = axis.live.position_m
        if position is None:  # the encoder not read yet: the first move reads it
            position = 0.0
        try:
            if choice < 0.55:
                await axis.move(MoveParams(position_m=rng.uniform(-LIMIT_M, LIMIT_M),
                                           max_step_frequency_hz=rng.choice([None, 10.0, 21.0])))
            elif choice < 0.8 and abs(position) < LIMIT_M * 0.8:
                speed = rng.uniform(2e-6, 30e-6)
                await axis.jog(JogParams(velocity_m_per_s=speed if position < 0 else -speed))
            else:
                await axis.hold()
            figures.commands += 1
        except CommandRejected:
            figures.refused += 1
        if axis.state is AxisState.FAULT and not axis.task_running:
            # a following error on a loaded machine: the operator clears and carries on
            with contextlib.suppress(CommandRejected):
                await axis.clear_fault()


async def soak(duration_s: float, warmup_s: float, seed: int = 0,
               trace: bool = False) -> SoakFigures:
    """Run the soak for ``duration_s`` and return the samples."""
    rng = random.Random(seed)
    figures = SoakFigures(duration_s, warmup_s, 0, 0)
    with tempfile.TemporaryDirectory() as tmp, boards(1) as (channel, _):
        path = Path(tmp) / "ledger.sqlite3"
        seed_ledger(path)  # learned tables to walk with, as after a campaign
        config = daemon_config(
            Path(tmp), [actuator("x", channel, operation={
                "min_position_m": -SOFT_LIMIT_M, "max_position_m": SOFT_LIMIT_M,
                "learning": True})],
            learning_worker="thread",
            ledger={"path": str(path), "trial_retention": TRIAL_RETENTION,
                    "state_retention": STATE_RETENTION})
        observer = CountingObserver()
        daemon = Daemon(config)
        daemon.add_observer(observer)
        if trace:
            tracemalloc.start()
        await daemon.start()
        commands: asyncio.Task[None] | None = None
        try:
            axis = daemon.axes["x"]
            commands = asyncio.create_task(_random_commands(axis, rng, figures))
            loop = asyncio.get_running_loop()
            started = loop.time()
            while (now := loop.time() - started) < duration_s:
                await asyncio.sleep(SAMPLE_PERIOD_S)
                if commands.done():
                    commands.result()  # its failure ends the soak, with the cause
                release_free_heap()
                python = tracemalloc.get_traced_memory()[0] if trace else None
                figures.samples.append(Sample(now, rss_bytes(), python, ledger_bytes(path),
                                              ledger_rows(path), threading.active_count()))
        finally:
            if commands is not None:
                commands.cancel()
                with contextlib.suppress(asyncio.CancelledError):
                    await commands
            await daemon.stop()
            if trace:
                tracemalloc.stop()
        figures.observed = dict(observer.counts)
    return figures


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--minutes", type=float, default=30.0)
    parser.add_argument("--warmup-s", type=float, default=60.0)
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--tracemalloc", action="store_true")
    parser.add_argument("--sqlite-cache-kib", type=int, default=None,
                        help="the ledger's SQLite page cache (default the ledger's own)")
    args = parser.parse_args()
    if args.sqlite_cache_kib is not None:  # an experiment: is the creep SQLite's cache?
        ledger_module.PAGE_CACHE_KIB = args.sqlite_cache_kib
    started = time.monotonic()
    figures = asyncio.run(soak(args.minutes * 60.0, args.warmup_s, args.seed,
                               trace=args.tracemalloc))
    print("\n".join(figures.lines()))
    print(f"(wall time {time.monotonic() - started:.0f} s)")


if __name__ == "__main__":
    main()
