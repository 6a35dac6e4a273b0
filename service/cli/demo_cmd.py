"""`piezo-ilc demo`: the whole system on one machine, no hardware, no network but loopback.

A simulated board on an in-process python-can virtual bus, the daemon with an embedded
default configuration (ledger in a fresh ``runs/demo-<time>/``), its Zenoh surface on a
free loopback port, and an operator session that starts the default campaign over Zenoh
and follows it live. At the end: a summary table and the path of the report PNG.
"""

from __future__ import annotations

import argparse
import json
import math
import socket
import time
import uuid
from pathlib import Path
from typing import TYPE_CHECKING, Any

if TYPE_CHECKING:
    from rich.console import Console

    from piezo_ilc.service.cli.watch_cmd import LiveView
    from piezo_ilc.service.config import DaemonConfig

DEMO_ACTUATOR = "x"
DEMO_TIMEOUT_S = 600.0  # the default campaign takes ~1 min; a loaded machine gets headroom
REFRESH_S = 0.25

EXIT_OK = 0
EXIT_FAILED = 1  # the campaign did not finish, or RMS(e_td) did not fall
EXIT_USAGE = 2  # an option the embedded configuration refuses


def register(subparsers: Any) -> None:
    parser = subparsers.add_parser(
        "demo", help="simulated board + daemon + Zenoh on loopback + default campaign + report"
    )
    parser.add_argument("--out", type=Path, help="run directory (default runs/demo-<time>)")
    parser.add_argument(
        "--trials", type=int, default=None, help="trials in the campaign (default: 20)"
    )
    parser.add_argument(
        "--frequencies",
        default=None,
        help="comma-separated f_alpha schedule [Hz] (default: the paper's 1,10,21,17)",
    )
    parser.add_argument("--seed", type=int, default=0, help="simulated board noise seed")
    parser.add_argument("--no-live", action="store_true", help="plain progress lines only")
    parser.set_defaults(handler=run)


def free_loopback_port() -> int:
    with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as sock:
        sock.bind(("127.0.0.1", 0))
        port: int = sock.getsockname()[1]
        return port


def demo_config(run_dir: Path, channel: str, port: int, args: argparse.Namespace) -> DaemonConfig:
    """The embedded configuration: one FD board, defaults everywhere else."""
    from piezo_ilc.service.config import config_from_mapping

    campaign: dict[str, Any] = {}
    if args.trials is not None:
        campaign["trials"] = args.trials
    if args.frequencies:
        campaign["step_frequencies_hz"] = [float(f) for f in args.frequencies.split(",")]
    data = {
        "ledger": {"path": str(run_dir / "ledger.sqlite3")},
        "status_period_s": 0.25,
        "log_level": "WARNING",
        "zenoh": {"listen": [f"tcp/127.0.0.1:{port}"]},
        "actuators": [
            {
                "name": DEMO_ACTUATOR,
                "node_id": 1,
                "fd": True,
                "bus": {"interface": "virtual", "channel": channel, "fd": True},
                "campaign": campaign,
            }
        ],
    }
    (run_dir / "demo-config.json").write_text(json.dumps(data, indent=2) + "\n")
    return config_from_mapping(data, source="piezo-ilc demo (embedded)")


async def _follow(view: LiveView, axis: Any, console: Console, live: bool) -> bool:
    """Show progress until the campaign ends; True when it finished normally."""
    import asyncio

    from rich.live import Live

    from piezo_ilc.service.api.models import AxisState

    started = time.monotonic()
    seen_active = False

    def finished() -> bool | None:
        nonlocal seen_active
        state = axis.state
        if state is AxisState.FAULT:
            return False
        if state is AxisState.STOPPED:  # someone stopped it (e.g. `piezo-ilc stop x`)
            return False
        if state is not AxisState.IDLE:
            seen_active = True
            return None
        return True if seen_active else None

    if live:
        with Live(view.render(), console=console, refresh_per_second=4) as display:
            while (done := finished()) is None:
                if time.monotonic() - started > DEMO_TIMEOUT_S:
                    return False
                await asyncio.sleep(REFRESH_S)
                display.update(view.render())
            display.update(view.render())
        return done
    reported = 0
    while (done := finished()) is None:
        if time.monotonic() - started > DEMO_TIMEOUT_S:
            return False
        await asyncio.sleep(REFRESH_S)
        trials = view.trial_list(DEMO_ACTUATOR)
        for t in trials[reported:]:
            td = t.metrics.rms_trend_deviation_m * 1e9 if t.metrics else math.nan
            console.print(
                f"trial {t.trial_index:3d}  f_alpha {t.mean_step_frequency_hz:6.2f} Hz"
                f"  RMS(e_td) {td:8.2f} nm  applied {t.update_applied}"
            )
        reported = len(trials)
    return done


async def _run_demo(
    args: argparse.Namespace, config: DaemonConfig, run_dir: Path, console: Console
) -> dict[str, Any]:
    import asyncio

    import can

    from piezo_ilc.service.cli.watch_cmd import LiveView
    from piezo_ilc.service.daemon import Daemon
    from piezo_ilc.service.zenoh_api.client import OperatorClient
    from piezo_ilc.service.zenoh_api.server import attach
    from piezo_ilc.service.zenoh_api.settings import ZenohSettings
    from piezo_ilc.sim_bus.board import SimulatedBoard

    channel = config.actuators[0].bus.channel
    endpoint = config.zenoh.listen[0]
    console.print(f"[bold]piezo-ilc demo[/bold]  run directory {run_dir}", soft_wrap=True)
    console.print(f"  simulated board on virtual CAN channel {channel}, Zenoh on {endpoint}")
    board_bus = can.Bus(interface="virtual", channel=channel)
    board = SimulatedBoard(board_bus, node_id=1, fd=True, seed=args.seed)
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
        campaign = config.actuators[0].campaign
        console.print(
            f"  campaign: {campaign.trials} trials, f_alpha {campaign.step_frequencies_hz} Hz "
            f"({campaign.profile.value}); starting it over Zenoh"
        )
        reply = await asyncio.to_thread(client.command, DEMO_ACTUATOR, "start")
        if not reply.ok:
            raise RuntimeError(f"the daemon refused start: {reply.reason}")
        axis = daemon.axes[DEMO_ACTUATOR]
        finished = await _follow(view, axis, console, live=not args.no_live)
        reason = axis.reason
        history = await asyncio.to_thread(client.history, DEMO_ACTUATOR, 1000)
    finally:
        if client is not None:
            await asyncio.to_thread(client.close)
        if surface is not None:
            await surface.close()
        await daemon.stop()
        board.stop()
        board_bus.shutdown()
    return {
        "finished": finished,
        "reason": reason,
        "trials": history.trials,
        "ledger": Path(config.ledger.path),
        "malformed": view.malformed,
        "zenoh_trials": len(view.trial_list(DEMO_ACTUATOR)),
    }


def _summary(console: Console, result: dict[str, Any]) -> tuple[float, float]:
    from rich.table import Table

    table = Table(title=f"campaign summary, actuator {DEMO_ACTUATOR!r}")
    for column in ("trial", "f_α [Hz]", "RMS(e) [nm]", "RMS(e_td) [nm]", "update", "reason"):
        table.add_column(column, justify="right" if column != "reason" else "left")
    values = []
    for t in result["trials"]:
        rms = t.metrics.rms_error_m * 1e9 if t.metrics else math.nan
        td = t.metrics.rms_trend_deviation_m * 1e9 if t.metrics else math.nan
        if math.isfinite(td):
            values.append(td)
        table.add_row(
            str(t.trial_index),
            f"{t.mean_step_frequency_hz:.3g}",
            f"{rms:.2f}",
            f"{td:.2f}",
            "applied" if t.update_applied else "refused",
            t.reason or "",
        )
    console.print(table)
    if not values:
        return math.nan, math.nan
    return values[0], values[-1]


def run(args: argparse.Namespace) -> int:
    import asyncio

    from rich.console import Console

    from piezo_ilc.service.report import ReportError, build_report

    console = Console()
    run_dir: Path = args.out or Path("runs") / time.strftime("demo-%Y%m%d-%H%M%S")
    run_dir.mkdir(parents=True, exist_ok=True)
    began = time.monotonic()
    from piezo_ilc.service.config import ConfigError

    try:
        config = demo_config(
            run_dir, f"piezo-demo-{uuid.uuid4().hex[:8]}", free_loopback_port(), args
        )
    except (ConfigError, ValueError) as exc:
        console.print(f"piezo-ilc demo: bad option: {exc}", markup=False)
        return EXIT_USAGE
    result = asyncio.run(_run_demo(args, config, run_dir, console))
    first, last = _summary(console, result)
    report_path = run_dir / "report.png"
    try:
        build_report(result["ledger"], report_path, actuator=DEMO_ACTUATOR)
    except ReportError as exc:
        console.print(f"[red]no report: {exc}[/red]")
        report_path = None  # type: ignore[assignment]
    elapsed = time.monotonic() - began
    console.print(
        f"RMS(e_td): first trial {first:.2f} nm → last trial {last:.2f} nm "
        f"({first / last:.1f}x lower)"
        if last > 0
        else "RMS(e_td): no metrics"
    )
    console.print(
        f"trial messages received over Zenoh: {result['zenoh_trials']}"
        f" (malformed: {result['malformed']})"
    )
    console.print(f"ledger: {result['ledger']}", soft_wrap=True)
    if report_path is not None:
        console.print(f"[bold]report: {report_path}[/bold]", soft_wrap=True)
    console.print(f"demo took {elapsed:.1f} s")
    ok = result["finished"] and math.isfinite(last) and last < first and report_path is not None
    if not result["finished"]:
        console.print(f"[red]the campaign did not finish: {result['reason']}[/red]")
    return EXIT_OK if ok else EXIT_FAILED
