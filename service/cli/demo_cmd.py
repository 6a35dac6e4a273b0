"""`piezo-ilc demo`: the whole system on one machine, no hardware, no network but loopback.

A simulated board on an in-process python-can virtual bus, the daemon with an embedded
default configuration (ledger in a fresh ``runs/demo-<time>/``), its Zenoh surface on
the documented default endpoint tcp/127.0.0.1:7447 (``--listen`` to change it), and an
operator session that starts the default campaign over Zenoh and follows it live, so
``piezo-ilc watch`` in a second terminal shows the same. At the end: a summary (RMS(e)
and RMS(e_td) per trial and per step frequency) and the path of the report PNG.
SIGINT and SIGTERM stop it cleanly: the daemon shuts down, the report is still written.
A pause or fault the demo cannot resolve ends it at once (within ``PAUSE_GRACE_S``) with
why, what to do now, the report of the trials so far and exit 1; so does an operating
phase whose moves fault or do not settle.
"""

from __future__ import annotations

import argparse
import asyncio
import contextlib
import json
import math
import shutil
import signal
import socket
import sys
import time
import uuid
from dataclasses import dataclass, field
from pathlib import Path
from typing import TYPE_CHECKING, Any

if TYPE_CHECKING:
    from collections.abc import Callable

    from rich.console import Console

    from piezo_ilc.service.api.models import HistoryEntry
    from piezo_ilc.service.axis.positioning import MoveOutcome
    from piezo_ilc.service.cli.watch_cmd import LiveView
    from piezo_ilc.service.config import DaemonConfig

DEMO_ACTUATOR = "x"
DEMO_TIMEOUT_S = 600.0  # the default campaign takes ~1 min; a loaded machine gets headroom
PAUSE_GRACE_S = 5.0  # a pause the daemon lifts itself (a reconnect) is over well within this
REFRESH_S = 0.25
SUMMARY_WIDTH = 80  # every line the demo prints fits a standard terminal
TERMS = "e = κ·α − y, the tracking error; e_td = e minus its straight-line trend in α"

EXIT_OK = 0
EXIT_FAILED = 1  # the campaign did not finish, or RMS(e_td) did not fall
EXIT_USAGE = 2  # an option the embedded configuration refuses, or the endpoint is taken


def register(subparsers: Any) -> None:
    from piezo_ilc.service.zenoh_api.endpoints import DEFAULT_ENDPOINT

    text = "simulated board + daemon + Zenoh on loopback + default campaign + report"
    parser = subparsers.add_parser("demo", help=text, description=text)
    parser.add_argument(
        "--out", type=Path, metavar="DIR", help="run directory (default runs/demo-<time>)"
    )
    parser.add_argument(
        "--trials", type=int, default=None, metavar="N", help="trials in the campaign (default 20)"
    )
    parser.add_argument(
        "--frequencies",
        default=None,
        metavar="HZ,HZ,...",
        help="f_alpha schedule [Hz], comma-separated (default: the paper's 1,10,21,17)",
    )
    parser.add_argument(
        "--seed", type=int, default=0, metavar="N", help="simulated board noise seed (default 0)"
    )
    parser.add_argument(
        "--listen",
        default=DEFAULT_ENDPOINT,
        metavar="ENDPOINT",
        help=f"Zenoh endpoint the daemon serves (default {DEFAULT_ENDPOINT}, where "
        "`piezo-ilc watch` looks without flags)",
    )
    parser.add_argument(
        "--record",
        type=Path,
        default=None,
        metavar="PATH",
        help="record the daemon's CAN traffic to this file (format by suffix, e.g. .blf, "
        ".asc); replay with python -m can.player",
    )
    parser.add_argument(
        "--classic",
        action="store_true",
        help="classic CAN 2.0 (telemetry decimated to 1 kHz) instead of CAN FD (10 kHz), as "
        "most USB-CAN adapters and the shipped example configuration (fd = false)",
    )
    parser.add_argument(
        "--no-live",
        action="store_true",
        help="plain progress lines instead of the live table (always so without a terminal)",
    )
    parser.set_defaults(handler=run)


def endpoint_in_use(endpoint: str) -> bool:
    """Whether a TCP endpoint on this machine already has a listener (other kinds: no)."""
    protocol, _, address = endpoint.partition("/")
    host, _, port = address.rpartition(":")
    if protocol != "tcp" or not port.isdigit():
        return False
    with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as probe:
        # SO_REUSEADDR: a closed demo's TIME_WAIT sockets do not count, a listener does.
        probe.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
        try:
            probe.bind((host.strip("[]"), int(port)))
        except OSError:
            return True
    return False


def entry_point() -> str:
    """How to run this installation's `piezo-ilc` from another shell: the bare name when
    PATH finds this very script, else its full path (a venv that is not activated)."""
    beside = Path(sys.executable).with_name("piezo-ilc")
    on_path = shutil.which("piezo-ilc")
    if on_path is not None and (not beside.exists() or Path(on_path).resolve() == beside.resolve()):
        return "piezo-ilc"
    if beside.exists():
        return str(beside)
    return f"{sys.executable} -m piezo_ilc.service.cli.main"


def watch_command(endpoint: str) -> str:
    """The line to paste in another terminal to watch this demo."""
    from piezo_ilc.service.zenoh_api.endpoints import DEFAULT_ENDPOINT

    command = f"{entry_point()} watch"
    return command if endpoint == DEFAULT_ENDPOINT else f"{command} --connect {endpoint}"


def what_to_do(outcome: str, reason: str | None) -> str:
    """The "what to do now" line after the campaign ended early."""
    why = (reason or "").lower()
    loaded = "watchdog" in why or "lag" in why or "diverg" in why
    busy = " (the machine looks too busy: close other programs first)" if loaded else ""
    if outcome == "paused":
        return (f"what to do now: run the demo again{busy}; a daemon's paused campaign "
                "continues with `piezo-ilc resume x` once the cause is gone")
    if outcome == "fault":
        return (f"what to do now: run the demo again{busy}; a daemon's fault is cleared "
                "with `piezo-ilc clear-fault x`, then `start x`")
    if outcome == "timeout":
        return (f"what to do now: the campaign took over {DEMO_TIMEOUT_S:.0f} s; run the "
                "demo on a quieter machine or with fewer trials (--trials 4)")
    return "what to do now: run the demo again (`piezo-ilc demo`)"


def demo_config(run_dir: Path, channel: str, args: argparse.Namespace) -> DaemonConfig:
    """The embedded configuration: one board (CAN FD, or classic with ``--classic``),
    defaults everywhere else."""
    from piezo_ilc.service.config import config_from_mapping

    campaign: dict[str, Any] = {}
    if args.trials is not None:
        campaign["trials"] = args.trials
    if args.frequencies:
        campaign["step_frequencies_hz"] = [float(f) for f in args.frequencies.split(",")]
    fd = not args.classic
    bus: dict[str, Any] = {"interface": "virtual", "channel": channel, "fd": fd}
    if args.record is not None:
        bus["log_path"] = str(args.record)
    data = {
        "ledger": {"path": str(run_dir / "ledger.sqlite3")},
        "status_period_s": 0.25,
        "log_level": "WARNING",
        "zenoh": {"listen": [args.listen]},
        "actuators": [
            {
                "name": DEMO_ACTUATOR,
                "node_id": 1,
                "fd": fd,
                "bus": bus,
                "campaign": campaign,
            }
        ],
    }
    config = config_from_mapping(data, source="piezo-ilc demo (embedded)")
    (run_dir / "demo-config.json").write_text(json.dumps(data, indent=2) + "\n")
    return config


def _nm(value_m: float) -> str:
    return f"{value_m * 1e9:.2f} nm" if math.isfinite(value_m) else "-"


def trial_line(t: Any, total: int | None) -> str:
    """One finished trial as a progress line (units on every figure)."""
    rms = t.metrics.rms_error_m if t.metrics else math.nan
    td = t.metrics.rms_trend_deviation_m if t.metrics else math.nan
    of = f"/{total}" if total else ""
    return (
        f"trial {t.trial_number}{of}  f_α {t.mean_step_frequency_hz:.3g} Hz  "
        f"RMS(e) {_nm(rms)}  RMS(e_td) {_nm(td)}  "
        f"update {'applied' if t.update_applied else 'refused'}"
    )


@dataclass
class DemoResult:
    finished: bool = False
    outcome: str = "interrupted"  # finished, paused, fault, stopped, timeout, interrupted
    reason: str | None = None
    trials: list[HistoryEntry] = field(default_factory=list)
    malformed: int = 0
    zenoh_trials: int = 0
    zenoh_windows: int = 0  # the operating phase's learned windows, also trial messages
    signal: signal.Signals | None = None  # the signal that ended the demo early
    recorded_s: float = 0.0  # the campaign's trials: recorded time
    wall_s: float = 0.0  # ... of the campaign's wall time
    moves: list[MoveOutcome] = field(default_factory=list)  # the operating phase
    moves_error: str | None = None  # why the operating phase did not finish


async def follow(
    view: LiveView,
    axis: Any,
    console: Console,
    live: bool,
    interrupted: asyncio.Event,
    trial_count: int,
    timeout_s: float = DEMO_TIMEOUT_S,
) -> str:
    """Show progress until the campaign ends: "finished", or why not ("paused" for longer
    than PAUSE_GRACE_S, "fault", "stopped", "timeout", "interrupted")."""
    from rich.live import Live

    from piezo_ilc.service.api.models import AxisState

    started = time.monotonic()
    seen_active = False
    paused_since: float | None = None

    def outcome() -> str | None:
        nonlocal seen_active, paused_since
        if interrupted.is_set():
            return "interrupted"
        state = axis.state
        if state is AxisState.FAULT:
            return "fault"
        if state is AxisState.STOPPED:  # e.g. `piezo-ilc stop x`
            return "stopped"
        if state is AxisState.PAUSED:  # the watchdog, the divergence guard, an operator
            now = time.monotonic()
            paused_since = now if paused_since is None else paused_since
            return "paused" if now - paused_since >= PAUSE_GRACE_S else None
        paused_since = None
        if time.monotonic() - started > timeout_s:
            return "timeout"
        if state is not AxisState.IDLE:
            seen_active = True
            return None
        return "finished" if seen_active else None

    async def tick() -> None:
        """Wait one refresh (less when interrupted)."""
        with contextlib.suppress(TimeoutError):
            await asyncio.wait_for(interrupted.wait(), REFRESH_S)

    if live:
        with Live(view.render(), console=console, refresh_per_second=4) as display:
            while (done := outcome()) is None:
                await tick()
                display.update(view.render())
            display.update(view.render())
        return done
    reported = 0
    while True:
        trials = view.trial_list(DEMO_ACTUATOR)
        for t in trials[reported:]:
            console.print(trial_line(t, trial_count), markup=False, highlight=False)
        reported = len(trials)
        if (done := outcome()) is not None:
            return done
        await tick()


def stop_lines(outcome: str, axis: Any) -> list[str]:
    """Why the campaign ended early, at once, and what to do now."""
    status = axis.status()
    faults, reason = list(status.faults), status.reason or axis.reason
    lines = [f"the demo stops: the campaign is {outcome}"
             + (f": {reason}" if reason else "")]
    if faults:
        lines.append("faults: " + ", ".join(faults))
    lines.append(what_to_do(outcome, reason))
    return lines


async def _run_demo(
    args: argparse.Namespace, config: DaemonConfig, run_dir: Path, console: Console, live: bool
) -> DemoResult:
    import can

    from piezo_ilc.service.cli.watch_cmd import LiveView
    from piezo_ilc.service.daemon import Daemon
    from piezo_ilc.service.zenoh_api.client import OperatorClient
    from piezo_ilc.service.zenoh_api.server import attach
    from piezo_ilc.service.zenoh_api.settings import ZenohSettings
    from piezo_ilc.sim_bus.board import SimulatedBoard

    result = DemoResult()
    interrupted = asyncio.Event()
    loop = asyncio.get_running_loop()

    def on_signal(sig: signal.Signals) -> None:
        if result.signal is None:
            result.signal = sig
            console.print(f"{sig.name}: stopping the demo cleanly…", markup=False)
        interrupted.set()

    installed = []
    for sig in (signal.SIGINT, signal.SIGTERM):
        try:
            loop.add_signal_handler(sig, on_signal, sig)
            installed.append(sig)
        except (NotImplementedError, RuntimeError, ValueError):  # not the main thread
            continue

    channel = config.actuators[0].bus.channel
    endpoint = config.zenoh.listen[0]

    def print_line(text: str) -> None:
        console.print(text, markup=False, highlight=False, soft_wrap=True)

    print_line(f"piezo-ilc demo, run directory {run_dir}")
    fd = config.actuators[0].fd
    print_line(f"  simulated board on virtual CAN channel {channel}")
    print_line("  bus: " + ("CAN FD (10 kHz telemetry)" if fd
                            else "classic CAN 2.0 (telemetry decimated to 1 kHz)"))
    print_line(f"  Zenoh: {endpoint}")
    print_line(f"  watch it from another terminal: {watch_command(endpoint)}")
    if args.record is not None:
        print_line(f"  recording the bus to {args.record}")
    board_bus = can.Bus(interface="virtual", channel=channel)
    board = SimulatedBoard(board_bus, node_id=1, fd=fd, seed=args.seed)
    board.start()
    daemon = Daemon(config)
    client: OperatorClient | None = None
    surface = None
    view = LiveView()
    try:
        await daemon.start()
        surface = await attach(daemon, config.zenoh)
        operator = ZenohSettings(connect=[endpoint], listen=[])
        client = await asyncio.to_thread(OperatorClient, operator)
        client.subscribe("status", view.on_payload, view.on_malformed)
        client.subscribe("trial", view.on_payload, view.on_malformed)
        client.watch_liveliness(view.on_alive)
        campaign = config.actuators[0].campaign
        frequencies = ", ".join(f"{f:g}" for f in campaign.step_frequencies_hz)
        print_line(
            f"  campaign: {campaign.trials} trials, f_α {frequencies} Hz "
            f"({campaign.profile.value}); starting it over Zenoh"
        )
        if not interrupted.is_set():
            reply = await asyncio.to_thread(client.command, DEMO_ACTUATOR, "start")
            if not reply.ok:
                raise RuntimeError(f"the daemon refused start: {reply.reason}")
            axis = daemon.axes[DEMO_ACTUATOR]
            result.outcome = await follow(view, axis, console, live, interrupted,
                                          campaign.trials)
            result.finished = result.outcome == "finished"
            result.reason = axis.reason
            if result.outcome not in ("finished", "interrupted"):
                for line in stop_lines(result.outcome, axis):  # at once, before the report
                    console.print(line, markup=False, highlight=False, style="red")
            timing = axis.campaign_timing
            result.recorded_s, result.wall_s = timing.recorded_s, timing.wall_s
            if result.finished and not interrupted.is_set():
                await _operate(axis, result, print_line, interrupted)
        history = (await asyncio.to_thread(client.history, DEMO_ACTUATOR, 1000)).trials
        # the campaign's trials (the operating phase's windows are learned from, no trials)
        result.trials = [t for t in history if t.kind == "campaign"]
    finally:
        if client is not None:
            await asyncio.to_thread(client.close)
        if surface is not None:
            await surface.close()
        await daemon.stop()
        board.stop()
        board_bus.shutdown()
        for sig in installed:
            loop.remove_signal_handler(sig)
    result.malformed = view.malformed
    received = view.trial_list(DEMO_ACTUATOR)
    result.zenoh_trials = sum(1 for t in received if t.kind == "campaign")
    result.zenoh_windows = len(received) - result.zenoh_trials
    return result


async def _operate(
    axis: Any, result: DemoResult, print_line: Callable[[str], None], interrupted: asyncio.Event
) -> None:
    """The operating phase: moves to targets across ±50 µm with the learned tables,
    measured on the board's telemetry; the axis is stopped afterwards."""
    from piezo_ilc.service.axis.positioning import DEMO_TARGETS_M, operating_phase

    targets = ", ".join(f"{t * 1e6:+g}" for t in DEMO_TARGETS_M)
    print_line(f"operating phase: moves to {targets} µm (learning on)")
    moves = asyncio.ensure_future(operating_phase(axis))
    stop = asyncio.ensure_future(interrupted.wait())
    try:
        await asyncio.wait({moves, stop}, return_when=asyncio.FIRST_COMPLETED)
        if moves.done():
            result.moves = moves.result()
    except (RuntimeError, TimeoutError, ValueError) as exc:  # faulted, refused, too slow
        result.moves_error = str(exc)
    finally:
        for task in (moves, stop):
            task.cancel()
        await asyncio.gather(moves, stop, return_exceptions=True)
        with contextlib.suppress(Exception):
            await axis.stop()


def _move_notes(result: DemoResult) -> list[str]:
    """The operating phase (and the campaign's use of time) in words."""
    notes = []
    if result.wall_s > 0:
        notes.append(
            f"campaign: {result.recorded_s:.1f} s of trials recorded in {result.wall_s:.1f} s "
            f"of walking ({result.recorded_s / result.wall_s:.0%})"
        )
    if result.moves:
        worst_rms = max(m.final_rms_m for m in result.moves)
        worst_over = max(m.overshoot_m for m in result.moves)
        worst_settle = max(m.settle_s for m in result.moves)
        notes.append(  # under 80 columns, as every line of the demo
            f"{len(result.moves)} moves across ±50 µm: final ≤ {worst_rms * 1e9:.2f} nm RMS, "
            f"overshoot ≤ {worst_over * 1e9:.1f} nm, settled +{worst_settle:.3f} s"
        )
    elif result.moves_error:
        notes.append(f"operating phase did not finish: {result.moves_error}")
    return notes


def _summary(console: Console, trials: list[HistoryEntry]) -> tuple[float, float]:
    from rich.table import Table
    from rich.text import Text

    from piezo_ilc.service.report import group_by_frequency

    table = Table(title=f"campaign summary, actuator {DEMO_ACTUATOR!r}", title_justify="left")
    for column in ("trial", "f_α [Hz]", "RMS(e) [nm]", "RMS(e_td) [nm]", "update"):
        table.add_column(Text(column), justify="right", no_wrap=True)
    values = []
    refused: dict[str, list[int]] = {}  # reason -> trials: stated once each, under the table
    for t in trials:
        rms = t.metrics.rms_error_m * 1e9 if t.metrics else math.nan
        td = t.metrics.rms_trend_deviation_m * 1e9 if t.metrics else math.nan
        if math.isfinite(td):
            values.append(td)
        if not t.update_applied:
            refused.setdefault(t.reason or "no reason given", []).append(t.trial_number)
        table.add_row(
            str(t.trial_number),  # as the progress lines, `status` and `history` count
            f"{t.mean_step_frequency_hz:.3g}",
            f"{rms:.2f}",
            f"{td:.2f}",
            "applied" if t.update_applied else "refused",
        )
    console.print(table)
    console.print(TERMS, markup=False, highlight=False)
    for reason, numbers in refused.items():
        listed = ", ".join(str(n) for n in numbers)
        console.print(f"refused (trial {listed}): {reason}", markup=False, highlight=False)
    groups = group_by_frequency(
        [t.mean_step_frequency_hz for t in trials],
        [t.metrics.rms_error_m if t.metrics else math.nan for t in trials],
        [t.metrics.rms_trend_deviation_m if t.metrics else math.nan for t in trials],
    )
    per_frequency = Table(title="per step frequency (first → latest trial)", title_justify="left")
    for column in ("f_α [Hz]", "trials", "RMS(e) [nm]", "RMS(e_td) [nm]"):
        per_frequency.add_column(Text(column), justify="right")
    for group in groups:
        first_e = next((v for v in group.rms_error_m if math.isfinite(v)), math.nan)
        per_frequency.add_row(
            f"{group.frequency_hz:.3g}",
            str(group.trials),
            f"{first_e * 1e9:.2f} → {group.last_rms_error_m * 1e9:.2f}",
            f"{group.first_rms_trend_deviation_m * 1e9:.2f} → "
            f"{group.last_rms_trend_deviation_m * 1e9:.2f}",
        )
    console.print(per_frequency)
    if not values:
        return math.nan, math.nan
    return values[0], values[-1]


def run(args: argparse.Namespace) -> int:
    from rich.console import Console

    from piezo_ilc.service.config import ConfigError
    from piezo_ilc.service.report import MoveSummary, ReportError, build_report
    from piezo_ilc.service.zenoh_api.errors import ZenohApiError

    console = Console(width=min(SUMMARY_WIDTH, Console().width))
    live = console.is_terminal and not args.no_live
    run_dir: Path = args.out or Path("runs") / time.strftime("demo-%Y%m%d-%H%M%S")
    try:
        run_dir.mkdir(parents=True, exist_ok=True)
        config = demo_config(run_dir, f"piezo-demo-{uuid.uuid4().hex[:8]}", args)
    except (ConfigError, ValueError, OSError) as exc:
        console.print(f"piezo-ilc demo: bad option: {exc}", markup=False)
        return EXIT_USAGE
    if endpoint_in_use(args.listen):
        console.print(
            f"piezo-ilc demo: {args.listen} is already in use (another demo or daemon?). "
            "Stop it, or serve elsewhere: piezo-ilc demo --listen tcp/127.0.0.1:7448",
            markup=False,
        )
        return EXIT_USAGE
    began = time.monotonic()
    try:
        result = asyncio.run(_run_demo(args, config, run_dir, console, live))
    except ZenohApiError as exc:  # e.g. the endpoint was taken in the meantime
        console.print(f"piezo-ilc demo: {exc}", markup=False)
        return EXIT_USAGE
    first, last = _summary(console, result.trials)
    if result.moves:
        from piezo_ilc.service.axis.positioning import outcome_lines

        console.print("operating phase (board telemetry):", markup=False)
        for line in outcome_lines(result.moves):
            console.print(f"  {line}", markup=False, highlight=False)
    notes = _move_notes(result)
    for line in notes:
        console.print(line, markup=False, highlight=False)
    report_path: Path | None = run_dir / "report.png"
    try:
        moves = [MoveSummary(m.target_m, m.final_rms_m, m.overshoot_m, m.settle_s)
                 for m in result.moves]
        problem = moves_problem(result)
        build_report(Path(config.ledger.path), run_dir / "report.png", actuator=DEMO_ACTUATOR,
                     notes=notes, moves=moves,
                     moves_note=f"operating phase: {problem}" if problem else "")
    except ReportError as exc:
        console.print(f"no report: {exc}", markup=False)
        report_path = None
    elapsed = time.monotonic() - began
    if math.isfinite(last) and last > 0:
        console.print(
            f"RMS(e_td): first trial {first:.2f} nm → last trial {last:.2f} nm "
            f"({first / last:.1f}x lower)"
        )
    else:
        console.print("RMS(e_td): no metrics")
    console.print(
        f"trial messages received over Zenoh: {result.zenoh_trials} (malformed: {result.malformed})"
        + (f"; operation windows: {result.zenoh_windows}" if result.zenoh_windows else "")
    )
    console.print(f"ledger: {config.ledger.path}", soft_wrap=True, markup=False)
    if report_path is not None:
        console.print(f"report: {report_path}", soft_wrap=True, markup=False, style="bold")
    console.print(f"demo took {elapsed:.1f} s")
    if result.signal is not None:
        return 128 + int(result.signal)
    operated = moves_ok(result)
    ok = (result.finished and math.isfinite(last) and last < first and report_path is not None
          and operated)
    if not result.finished:
        console.print(f"the campaign did not finish ({result.outcome}): {result.reason}",
                      markup=False, style="red")
        console.print(what_to_do(result.outcome, result.reason), markup=False)
    elif not operated:
        problem = "see above" if result.moves_error else moves_problem(result)
        console.print(f"the operating phase failed: {problem}", markup=False, style="red")
        console.print("what to do now: run the demo again; if moves keep failing, the "
                      "report's moves panel and `piezo-ilc history` show where", markup=False)
    return EXIT_OK if ok else EXIT_FAILED


def moves_problem(result: DemoResult) -> str | None:
    """Why the operating phase failed (None: every move settled in position)."""
    if result.moves_error:
        return result.moves_error
    if not result.moves:
        return "no move was made"
    unsettled = [m for m in result.moves if not (m.in_position and math.isfinite(m.settle_s))]
    if unsettled:
        targets = ", ".join(f"{m.target_m * 1e6:+g} µm" for m in unsettled)
        return f"{len(unsettled)} of {len(result.moves)} moves did not settle ({targets})"
    return None


def moves_ok(result: DemoResult) -> bool:
    return moves_problem(result) is None
