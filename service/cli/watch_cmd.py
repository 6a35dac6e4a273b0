"""`piezo-ilc watch`: a live terminal view (rich) of every actuator on the Zenoh network.

Per actuator: state, campaign and trial progress bars, f_alpha, iteration, the last
RMS(e_td) and its trend over the trials as a small sparkline, faults and reason.
``LiveView`` is also what `demo` shows while its campaign runs.
"""

from __future__ import annotations

import argparse
import math
import threading
import time
from typing import TYPE_CHECKING, Any

if TYPE_CHECKING:
    from pydantic import BaseModel
    from rich.console import RenderableType

    from piezo_ilc.service.api.models import HistoryEntry, StatusPayload, TrialPayload

SPARK = "▁▂▃▄▅▆▇█"
TREND_LENGTH = 30  # trials shown in the sparkline
REFRESH_PER_S = 4.0
BAR_WIDTH = 16


def sparkline(values: list[float]) -> str:
    """Unicode bars of ``values`` on a log scale (RMS spans decades); NaN → space."""
    finite = [v for v in values if v > 0 and math.isfinite(v)]
    if not finite:
        return ""
    low, high = math.log10(min(finite)), math.log10(max(finite))
    span = high - low or 1.0
    out = []
    for value in values:
        if not (value > 0 and math.isfinite(value)):
            out.append(" ")
            continue
        level = (math.log10(value) - low) / span
        out.append(SPARK[min(len(SPARK) - 1, int(level * (len(SPARK) - 1) + 0.5))])
    return "".join(out)


def bar(fraction: float, width: int = BAR_WIDTH) -> str:
    fraction = min(1.0, max(0.0, fraction))
    filled = round(fraction * width)
    return "█" * filled + "░" * (width - filled)


class LiveView:
    """What the watcher knows; fed from Zenoh threads, rendered on the main thread."""

    def __init__(self) -> None:
        self._lock = threading.Lock()
        self.statuses: dict[str, StatusPayload] = {}
        self.trials: dict[str, list[TrialPayload | HistoryEntry]] = {}
        self.malformed = 0
        self.last_malformed: str | None = None

    def on_payload(self, payload: BaseModel) -> None:
        from piezo_ilc.service.api.models import StatusPayload, TrialPayload

        with self._lock:
            if isinstance(payload, StatusPayload):
                self.statuses[payload.actuator] = payload
            elif isinstance(payload, TrialPayload):
                self.trials.setdefault(payload.actuator, []).append(payload)

    def on_malformed(self, key: str, error: Exception) -> None:
        with self._lock:
            self.malformed += 1
            self.last_malformed = f"{key}: {error}"

    def seed_history(self, actuator: str, entries: list[HistoryEntry]) -> None:
        """Trials finished before the watcher started, so the trend is complete."""
        with self._lock:
            self.trials.setdefault(actuator, [])[:0] = entries

    def trial_list(self, actuator: str) -> list[TrialPayload | HistoryEntry]:
        with self._lock:
            return list(self.trials.get(actuator, []))

    def render(self) -> RenderableType:
        from rich.console import Group
        from rich.table import Table
        from rich.text import Text

        table = Table(title="piezo-ilc actuators", expand=False)
        for column in (
            "actuator",
            "state",
            "campaign",
            "trial",
            "f_α [Hz]",
            "iter",
            "RMS(e_td) [nm]",
            "trend",
            "faults / reason",
        ):
            table.add_column(column)
        with self._lock:
            statuses = dict(self.statuses)
            trials = {k: list(v) for k, v in self.trials.items()}
            malformed = self.malformed
        for name in sorted(set(statuses) | set(trials)):
            status = statuses.get(name)
            done = trials.get(name, [])
            rms = [t.metrics.rms_trend_deviation_m * 1e9 if t.metrics else math.nan for t in done][
                -TREND_LENGTH:
            ]
            last = f"{rms[-1]:.2f}" if rms and math.isfinite(rms[-1]) else "-"
            if status is None:
                table.add_row(name, "?", "", "", "", "", last, sparkline(rms), "")
                continue
            campaign = ""
            if status.trial_index is not None and status.trial_count:
                campaign = (  # the bar shows trials done, the label the current trial
                    f"{bar(status.trial_index / status.trial_count)} "
                    f"{status.trial_index + 1}/{status.trial_count}"
                )
            trial = bar(status.trial_progress) if status.trial_index is not None else ""
            notes = ", ".join(status.faults) or (status.reason or "")
            style = {
                "fault": "bold red",
                "paused": "yellow",
                "running": "green",
                "learning": "cyan",
            }.get(status.state.value, "")
            table.add_row(
                name,
                Text(status.state.value, style=style),
                campaign,
                trial,
                f"{status.step_frequency_hz:.3g}",
                str(status.iteration),
                last,
                sparkline(rms),
                notes,
            )
        footer = Text(f"{malformed} malformed payloads dropped", style="red") if malformed else ""
        return Group(table, footer)


def register(subparsers: Any) -> None:
    from piezo_ilc.service.cli.operator_cmd import add_connection_options

    parser = subparsers.add_parser("watch", help="live view of every actuator (Ctrl-C ends)")
    parser.add_argument("--duration", type=float, default=None, help="stop after this many seconds")
    add_connection_options(parser)
    parser.set_defaults(handler=run)


def run(args: argparse.Namespace) -> int:
    from rich.console import Console
    from rich.live import Live

    from piezo_ilc.service.cli.operator_cmd import with_client
    from piezo_ilc.service.zenoh_api.client import OperatorClient
    from piezo_ilc.service.zenoh_api.errors import ZenohApiError

    console = Console()

    def action(client: OperatorClient) -> int:
        view = LiveView()
        client.subscribe("status", view.on_payload, view.on_malformed)
        client.subscribe("trial", view.on_payload, view.on_malformed)
        for name in client.actuators():
            try:
                view.seed_history(name, client.history(name, TREND_LENGTH).trials)
                view.on_payload(client.status(name))
            except ZenohApiError as exc:  # shown, not fatal: the live feed may still come
                view.on_malformed(name, exc)
        deadline = None if args.duration is None else time.monotonic() + args.duration
        with Live(view.render(), console=console, refresh_per_second=REFRESH_PER_S) as live:
            while deadline is None or time.monotonic() < deadline:
                time.sleep(1.0 / REFRESH_PER_S)
                live.update(view.render())
        return 0

    return with_client(args, action)
