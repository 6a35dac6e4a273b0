"""CLI start-up: what `--version`, `status` and `estop` import and how long they take, and
the time from spawning `piezo-ilc estop x` in a shell to the ESTOP frame on the bus.

One `piezo-ilc lab` (free loopback ports) plays the lab. This process joins the lab's CAN
bus as one more python-can-remote client (what a recorder does) and stamps the ESTOP
command frame with ``time.perf_counter`` — the same clock that stamped the spawn, so the
figure is spawn → frame seen by another process on the bus (the websocket hop included:
an upper bound of spawn → frame sent). Printed, per phase:

- ``-X importtime`` totals (sum of the self times) of each command, median (min–max) of
  ``--runs`` runs, and the largest imports of the median run;
- wall time from spawn to exit, median (min–max) of ``--runs`` runs;
- estop: spawn → ESTOP frame on the bus, median (min–max); after each e-stop a
  `clear-fault` (not timed) readies the next.

``--load N`` runs the same again with N busy processes (``while True: pass`` at this
process's nice level, stopped at exit) and prints the ratios loaded/quiet, measured in
this one run. The targets of issue 20: start ≤ 0.3 s, spawn → ESTOP frame ≤ 0.5 s.

Run: ``.venv/bin/python benchmarks/bench_cli_startup.py [--runs 7] [--load 2]``.
"""

from __future__ import annotations

import argparse
import multiprocessing
import os
import queue
import socket
import statistics
import subprocess
import sys
import tempfile
import threading
import time
from collections.abc import Iterator, Sequence
from contextlib import contextmanager
from dataclasses import dataclass
from pathlib import Path

import can

from piezo_ilc.drivers.protocol import codec
from piezo_ilc.drivers.protocol.constants import COMMAND_ID, Command, frame_id
from piezo_ilc.service.cli.lab_cmd import READY_LINE

REPO = Path(__file__).resolve().parents[1]
ENTRY = [sys.executable, "-m", "piezo_ilc.service.cli.main"]
NODE = 1  # the lab's first board, actuator x
LAB_READY_TIMEOUT_S = 180.0  # the lab imports numpy, scipy, zenoh; under load it takes long
COMMAND_TIMEOUT_S = 60.0
FRAME_TIMEOUT_S = 10.0  # an ESTOP frame later than this is a failure, not a figure
TOP_IMPORTS = 3


def free_port() -> int:
    with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as sock:
        sock.bind(("127.0.0.1", 0))
        port: int = sock.getsockname()[1]
        return port


def spin() -> None:
    """A busy process: one core's worth of load."""
    while True:
        pass


@contextmanager
def busy_processes(count: int) -> Iterator[None]:
    processes = [multiprocessing.Process(target=spin, daemon=True) for _ in range(count)]
    for process in processes:
        process.start()
    try:
        yield
    finally:
        for process in processes:
            process.terminate()
        for process in processes:
            process.join(5)


@dataclass
class Lab:
    endpoint: str
    bus_url: str
    process: subprocess.Popen[str]


@contextmanager
def running_lab() -> Iterator[Lab]:
    endpoint = f"tcp/127.0.0.1:{free_port()}"
    bus_port = free_port()
    with tempfile.TemporaryDirectory(prefix="bench-cli-") as tmp:
        process = subprocess.Popen(
            [*ENTRY, "lab", "--listen", endpoint, "--bus-port", str(bus_port),
             "--ledger", str(Path(tmp) / "ledger.sqlite3")],
            cwd=REPO, stdout=subprocess.PIPE, stderr=subprocess.DEVNULL, text=True,
            env={**os.environ, "PYTHONUNBUFFERED": "1"},
        )
        try:
            lines: queue.Queue[str] = queue.Queue()
            assert process.stdout is not None
            stdout = process.stdout

            def read_lines() -> None:
                for line in stdout:
                    lines.put(line)

            threading.Thread(target=read_lines, daemon=True).start()
            deadline = time.monotonic() + LAB_READY_TIMEOUT_S
            while True:
                line = lines.get(timeout=max(0.1, deadline - time.monotonic()))
                if line.startswith(READY_LINE):
                    break
            yield Lab(endpoint, f"ws://127.0.0.1:{bus_port}/", process)
        finally:
            process.terminate()
            process.wait(60)


class EstopStamp:
    """Joins the bus and stamps each ESTOP command frame for the board (perf_counter)."""

    def __init__(self, url: str) -> None:
        self.bus = can.Bus(interface="remote", channel=url, fd=True)
        self.stamps: queue.Queue[float] = queue.Queue()
        self._running = True
        self._thread = threading.Thread(target=self._listen, daemon=True)
        self._thread.start()

    def _listen(self) -> None:
        command_id = frame_id(COMMAND_ID, NODE)
        while self._running:
            msg = self.bus.recv(0.1)
            if msg is None or msg.arbitration_id != command_id:
                continue
            stamp = time.perf_counter()
            try:
                decoded = codec.decode_command(bytes(msg.data))
            except Exception:  # another kind of frame on that id: not ours to judge
                continue
            if decoded.command is Command.ESTOP:
                self.stamps.put(stamp)

    def close(self) -> None:
        self._running = False
        self._thread.join(2)
        self.bus.shutdown()


def run(argv: Sequence[str]) -> tuple[float, subprocess.CompletedProcess[str]]:
    started = time.perf_counter()
    result = subprocess.run([*ENTRY, *argv], cwd=REPO, capture_output=True, text=True,
                            timeout=COMMAND_TIMEOUT_S, check=False)
    return time.perf_counter() - started, result


def import_report(argv: Sequence[str]) -> tuple[float, list[tuple[float, str]]]:
    """Total -X importtime (sum of self times) [s], and the largest cumulative imports."""
    result = subprocess.run([sys.executable, "-X", "importtime", *ENTRY[1:], *argv],
                            cwd=REPO, capture_output=True, text=True,
                            timeout=COMMAND_TIMEOUT_S, check=False)
    total_us = 0
    top_level: list[tuple[float, str]] = []
    for line in result.stderr.splitlines():
        if not line.startswith("import time:") or "self [us]" in line:
            continue
        self_us, cumulative_us, name = line.removeprefix("import time:").split("|")
        total_us += int(self_us)
        if not name.startswith("  "):  # one space: imported by the command itself
            top_level.append((int(cumulative_us) / 1e6, name.strip()))
    return total_us / 1e6, sorted(top_level, reverse=True)[:TOP_IMPORTS]


def summary(values: list[float]) -> str:
    return (f"{statistics.median(values) * 1e3:7.1f} ms "
            f"({min(values) * 1e3:.1f}–{max(values) * 1e3:.1f})")


def measure(lab: Lab, runs: int, stamp: EstopStamp) -> dict[str, float]:
    """Print one phase's figures; the medians by name."""
    connect = ["--connect", lab.endpoint]
    commands = {"--version": ["--version"], "status": ["status", "x", *connect],
                "estop": ["estop", "x", *connect]}
    medians: dict[str, float] = {}
    for name, argv in commands.items():
        reports = []
        for _ in range(runs):
            reports.append(import_report(argv))
            if name == "estop":
                run(["clear-fault", "x", *connect])
        totals = [total for total, _ in reports]
        _, tops = sorted(reports, key=lambda report: report[0])[len(reports) // 2]
        biggest = ", ".join(f"{module} {seconds * 1e3:.0f} ms" for seconds, module in tops)
        print(f"  {name:<9} -X importtime total {summary(totals)}  (median run's largest: "
              f"{biggest})")
        medians[f"{name} imports"] = statistics.median(totals)
    for name, argv in commands.items():
        walls: list[float] = []
        to_frame: list[float] = []
        for _ in range(runs):
            while not stamp.stamps.empty():
                stamp.stamps.get()
            spawned = time.perf_counter()
            wall, result = run(argv)
            if result.returncode != 0:
                raise SystemExit(f"{name} failed ({result.returncode}): {result.stderr}")
            walls.append(wall)
            if name == "estop":
                to_frame.append(stamp.stamps.get(timeout=FRAME_TIMEOUT_S) - spawned)
                cleared = run(["clear-fault", "x", *connect])[1]
                if cleared.returncode != 0:
                    raise SystemExit(f"clear-fault failed: {cleared.stderr}")
        print(f"  {name:<9} spawn → exit            {summary(walls)}")
        medians[f"{name} wall"] = statistics.median(walls)
        if to_frame:
            print(f"  {'estop':<9} spawn → ESTOP on the bus {summary(to_frame)}")
            medians["estop to frame"] = statistics.median(to_frame)
    return medians


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0] if __doc__ else None)
    parser.add_argument("--runs", type=int, default=7, help="runs per wall figure (median)")
    parser.add_argument("--load", type=int, default=0, metavar="N",
                        help="also measure with N busy processes (0: quiet only)")
    args = parser.parse_args()
    print(f"CLI start-up, {args.runs} runs per figure, {os.cpu_count()} CPUs, "
          f"load average {os.getloadavg()[0]:.2f} at start")
    with running_lab() as lab:
        stamp = EstopStamp(lab.bus_url)
        try:
            print(f"quiet: no busy processes of this benchmark (load average "
                  f"{os.getloadavg()[0]:.2f}):")
            quiet = measure(lab, args.runs, stamp)
            if args.load > 0:
                with busy_processes(args.load):
                    print(f"under load ({args.load} busy processes, load average "
                          f"{os.getloadavg()[0]:.2f}):")
                    loaded = measure(lab, args.runs, stamp)
                print("loaded / quiet (medians, this run):")
                for key, value in quiet.items():
                    print(f"  {key:<16} {loaded[key] / value:5.2f}x")
        finally:
            stamp.close()


if __name__ == "__main__":
    main()
