"""`piezo-ilc watch`: a live terminal view (rich) of every actuator on the Zenoh network.

Per actuator: state, campaign and trial progress bars, f_alpha, iteration; position,
target and in-position; per campaign step frequency: the latest RMS(e) and RMS(e_td) with
the trend of RMS(e_td) over its trials; the windows of normal operation summarised in one
row (their count, f_alpha range and latest RMS), so the table stays bounded; faults and
reason. Trials are numbered from 1 (service/trial_numbers.py). A restarted daemon (another
``daemon_run_id``) starts a new view of that actuator; the earlier run's trials are
summarised in one line, never merged. An actuator whose liveliness token goes (daemon
stopped, link lost) is shown as gone, with the time since. ``watch`` waits for a daemon
when none is up yet. Everything fits an 80-column terminal. ``LiveView`` is also what
`demo` shows.
"""

from __future__ import annotations

import argparse
import math
import sys
import threading
import time
from dataclasses import dataclass
from typing import TYPE_CHECKING, Any

if TYPE_CHECKING:
    from pydantic import BaseModel
    from rich.console import RenderableType

    from piezo_ilc.service.api.models import HistoryEntry, StatusPayload, TrialPayload
    from piezo_ilc.service.zenoh_api.client import OperatorClient

SPARK = "▁▂▃▄▅▆▇█"
TREND_LENGTH = 12  # trials per frequency shown in the sparkline
HISTORY_SEED = 200  # trials fetched from the ledger when an actuator appears
REFRESH_PER_S = 4.0
BAR_WIDTH = 10
RECONNECT_PERIOD_S = 1.0  # how often `watch` retries while no daemon is reachable
LINE_WIDTH = 80
WHAT_TO_DO = {  # state -> the operator's next step, shown under the tables
    "paused": "remove the cause above, then `piezo-ilc resume {name}`",
    "fault": "`piezo-ilc clear-fault {name}`, then `start {name}` or `move {name}`",
}
FREQUENCY_ROWS = 8  # campaign step frequencies shown per actuator; more are summarised
OPERATION = "operation"  # the kind of a window walked in normal operation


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


def _nm(value_m: float) -> str:
    return f"{value_m * 1e9:.2f}" if math.isfinite(value_m) else "-"


def _um(value_m: float | None) -> str:
    return "-" if value_m is None or not math.isfinite(value_m) else f"{value_m * 1e6:.3f}"


def _last_td(trials: list[TrialPayload | HistoryEntry]) -> str:
    finite = [t.metrics.rms_trend_deviation_m for t in trials if t.metrics is not None]
    return f"last RMS(e_td) {_nm(finite[-1])} nm" if finite else "no metrics"


@dataclass(frozen=True)
class EarlierRun:
    """What an actuator's earlier daemon run left in the view: one summary line."""

    run_id: str | None
    trials: int
    last: str


class LiveView:
    """What the watcher knows; fed from Zenoh threads, rendered on the main thread.

    Payloads arrive already checked by the client: each names the actuator of the key
    it was published under.
    """

    def __init__(self, clock: Any = time.monotonic) -> None:
        self._lock = threading.Lock()
        self._clock = clock
        self.statuses: dict[str, StatusPayload] = {}
        self.trials: dict[str, list[TrialPayload | HistoryEntry]] = {}
        self.alive: dict[str, bool] = {}
        self.gone_at: dict[str, float] = {}
        self.seeded: set[str] = set()
        self.runs: dict[str, tuple[str, float]] = {}  # actuator -> (run id, its start)
        self.earlier: dict[str, list[EarlierRun]] = {}
        self.malformed = 0
        self.last_malformed: str | None = None

    def _follow_run(self, actuator: str, run_id: str, started_unix_s: float) -> bool:
        """Whether a payload is of the daemon run shown; a newer run replaces it and the
        shown one's trials become one earlier-run line (lock held)."""
        known = self.runs.get(actuator)
        if known is not None and known[0] == run_id:
            return True
        if known is not None and started_unix_s < known[1]:
            return False  # a late payload of an earlier run: not mixed in
        self.runs[actuator] = (run_id, started_unix_s)
        if known is None:  # history seeded before the run was known: split off older runs
            self._split_earlier(actuator, started_unix_s)
            return True
        shown = self.trials.pop(actuator, [])
        self.earlier.setdefault(actuator, []).append(
            EarlierRun(None if known is None else known[0], len(shown), _last_td(shown))
        )
        self.statuses.pop(actuator, None)
        self.seeded.discard(actuator)  # the new run's history is fetched again
        return True

    def _split_earlier(self, actuator: str, started_unix_s: float) -> None:
        """Trials that finished before this run started: one earlier-run line (lock held)."""
        shown = self.trials.get(actuator, [])
        before = [t for t in shown if t.time_unix_s < started_unix_s]
        if before:
            self.earlier.setdefault(actuator, []).append(
                EarlierRun(None, len(before), _last_td(before)))
            self.trials[actuator] = [t for t in shown if t.time_unix_s >= started_unix_s]

    def on_payload(self, payload: BaseModel) -> None:
        from piezo_ilc.service.api.models import StatusPayload, TrialPayload

        with self._lock:
            if isinstance(payload, StatusPayload | TrialPayload) and not self._follow_run(
                payload.actuator, payload.daemon_run_id, payload.daemon_started_unix_s
            ):
                return
            if isinstance(payload, StatusPayload):
                self.statuses[payload.actuator] = payload
            elif isinstance(payload, TrialPayload):
                self.trials.setdefault(payload.actuator, []).append(payload)

    def on_alive(self, actuator: str, alive: bool) -> None:
        with self._lock:
            self.alive[actuator] = alive
            if alive:
                self.gone_at.pop(actuator, None)
            else:
                self.gone_at[actuator] = self._clock()

    def on_malformed(self, key: str, error: Exception) -> None:
        with self._lock:
            self.malformed += 1
            self.last_malformed = f"{key}: {error}"

    def seed_history(self, actuator: str, entries: list[HistoryEntry]) -> None:
        """Trials this daemon run finished before the watcher saw the actuator, so the
        trend is complete; the ledger's trials of earlier runs become one summary line."""
        with self._lock:
            known = self.trials.setdefault(actuator, [])
            # A trial may have arrived live while the history query was under way.
            live = {(t.campaign_id, t.kind, t.trial_index) for t in known}
            known[:0] = [e for e in entries if (e.campaign_id, e.kind, e.trial_index) not in live]
            run = self.runs.get(actuator)
            if run is not None:
                self._split_earlier(actuator, run[1])
            self.seeded.add(actuator)

    def unseeded(self) -> list[str]:
        """Live actuators whose history has not been fetched yet."""
        with self._lock:
            return sorted(a for a, up in self.alive.items() if up and a not in self.seeded)

    def trial_list(self, actuator: str) -> list[TrialPayload | HistoryEntry]:
        with self._lock:
            return list(self.trials.get(actuator, []))

    def render(self) -> RenderableType:
        from rich import box
        from rich.console import Group
        from rich.table import Table
        from rich.text import Text

        from piezo_ilc.service.report import group_by_frequency
        from piezo_ilc.service.zenoh_api.untrusted import printable

        with self._lock:
            statuses = dict(self.statuses)
            trials = {k: list(v) for k, v in self.trials.items()}
            alive = dict(self.alive)
            gone_at = dict(self.gone_at)
            earlier = {k: list(v) for k, v in self.earlier.items()}
            malformed = self.malformed
        now = self._clock()
        names = sorted(set(statuses) | set(trials) | set(alive))

        def table(title: str, columns: tuple[tuple[str, str], ...]) -> Table:
            made = Table(
                title=title,
                title_justify="left",
                box=box.SIMPLE_HEAD,
                padding=(0, 1),
                collapse_padding=True,
                pad_edge=False,
                show_edge=False,
            )
            for column, justify in columns:
                made.add_column(
                    Text(column),  # a Text: "[nm]" would be read as rich markup
                    justify=justify,  # type: ignore[arg-type]
                    no_wrap=True,
                    min_width=len(column),  # headers are never cut
                )
            return made

        state_table = table(
            "piezo-ilc actuators",
            (
                ("actuator", "left"),
                ("state", "left"),
                ("campaign", "left"),
                ("trial", "left"),
                ("f_α [Hz]", "right"),
                ("iter", "right"),
            ),
        )
        position_table = table(
            "position",
            (
                ("actuator", "left"),
                ("position [µm]", "right"),
                ("target [µm]", "right"),
                ("in position", "left"),
            ),
        )
        result_table = table(
            "RMS per f_α (latest trial; operation: all windows in one row)",
            (
                ("actuator", "left"),
                ("f_α [Hz]", "right"),
                ("trials", "right"),
                ("RMS(e) [nm]", "right"),
                ("RMS(e_td) [nm]", "right"),
                ("e_td trend", "left"),
            ),
        )
        notes: list[Text] = []
        for name in names:
            shown = Text(printable(name)[:16])
            status = statuses.get(name)
            if name in gone_at:
                state = Text("gone", style="dim")
                notes.append(
                    Text(
                        f"{printable(name)}: liveliness lost "
                        f"{now - gone_at[name]:.0f} s ago (daemon stopped or "
                        "unreachable); last values shown",
                        style="dim",
                    )
                )
            elif status is None:
                state = Text("?")
            else:
                state = Text(
                    status.state.value,
                    style={
                        "fault": "bold red",
                        "paused": "yellow",
                        "running": "green",
                        "learning": "cyan",
                    }.get(status.state.value, ""),
                )
            campaign = trial = frequency = iteration = ""
            if status is not None:
                position_table.add_row(
                    Text(printable(name)[:16]),
                    _um(status.position_m),
                    _um(status.target_position_m),
                    "yes" if status.in_position else "no",
                )
                if status.trial_index is not None and status.trial_count:
                    campaign = (  # the bar shows trials done, the label the current trial
                        f"{bar(status.trial_index / status.trial_count)} "
                        f"{status.trial_number}/{status.trial_count}"
                    )
                    trial = bar(status.trial_progress, 8)
                frequency = f"{status.step_frequency_hz:.3g}"
                iteration = str(status.iteration)
                text = ", ".join(status.faults) or (status.reason or "")
                if text:
                    notes.append(
                        Text(
                            f"{printable(name)}: {printable(text)}",
                            style="red" if status.faults else "",
                        )
                    )
                todo = WHAT_TO_DO.get(status.state.value)
                if todo:
                    notes.append(Text(f"{printable(name)}: what to do now: "
                                      + todo.format(name=printable(name))))
            state_table.add_row(shown, state, campaign, trial, frequency, iteration)
            done = trials.get(name, [])
            campaign_trials = [t for t in done if t.kind != OPERATION]
            windows = [t for t in done if t.kind == OPERATION]
            groups = group_by_frequency(
                [t.mean_step_frequency_hz for t in campaign_trials],
                [t.metrics.rms_error_m if t.metrics else math.nan for t in campaign_trials],
                [t.metrics.rms_trend_deviation_m if t.metrics else math.nan
                 for t in campaign_trials],
            )
            for group in groups[:FREQUENCY_ROWS]:
                result_table.add_row(
                    Text(printable(name)[:16]),
                    f"{group.frequency_hz:.3g}",
                    str(group.trials),
                    _nm(group.last_rms_error_m),
                    _nm(group.last_rms_trend_deviation_m),
                    sparkline(group.rms_trend_deviation_m[-TREND_LENGTH:]),
                )
            if len(groups) > FREQUENCY_ROWS:
                rest = groups[FREQUENCY_ROWS:]
                notes.append(Text(
                    f"{printable(name)}: {len(rest)} more step frequencies "
                    f"({rest[0].frequency_hz:.3g}…{rest[-1].frequency_hz:.3g} Hz, "
                    f"{sum(g.trials for g in rest)} trials) not shown"))
            if windows:  # one row however many f_α the moves walked at
                frequencies = [abs(t.mean_step_frequency_hz) for t in windows]
                result_table.add_row(
                    Text(printable(name)[:16]),
                    f"{min(frequencies):.3g}–{max(frequencies):.3g}",
                    str(len(windows)),
                    _nm(_last_finite_of(windows, "rms_error_m")),
                    _nm(_last_finite_of(windows, "rms_trend_deviation_m")),
                    "operation",
                )
            for run in earlier.get(name, [])[-1:]:
                total = sum(r.trials for r in earlier[name])
                notes.append(Text(
                    f"{printable(name)}: earlier daemon runs kept apart: {total} trials, "
                    f"{run.last}", style="dim"))
        parts: list[RenderableType] = [state_table]
        if position_table.row_count:
            parts.append(position_table)
        if result_table.row_count:
            parts.append(result_table)
        parts += notes
        if not names:
            parts.append(Text("waiting for an actuator to be announced…", style="dim"))
        if malformed:
            parts.append(Text(f"{malformed} malformed payloads dropped", style="red"))
        return Group(*parts)


def _last_finite_of(trials: list[TrialPayload | HistoryEntry], metric: str) -> float:
    """The latest finite value of one metric over ``trials`` (NaN: none has it)."""
    values = [getattr(t.metrics, metric) for t in trials if t.metrics is not None]
    finite = [float(v) for v in values if math.isfinite(v)]
    return finite[-1] if finite else math.nan


def register(subparsers: Any) -> None:
    from piezo_ilc.service.cli.operator_cmd import add_connection_options, positive_seconds

    text = "live view of every actuator; waits for daemons (Ctrl-C ends)"
    parser = subparsers.add_parser("watch", help=text, description=text)
    parser.add_argument(
        "--duration",
        type=positive_seconds,
        default=None,
        metavar="SECONDS",
        help="end after this long (default: until Ctrl-C); exit 3 if no daemon came by then",
    )
    add_connection_options(parser)
    parser.set_defaults(handler=run)


def connect_when_up(args: argparse.Namespace, deadline: float | None) -> OperatorClient | None:
    """An open client as soon as a daemon (or router) answers; None at the deadline."""
    from piezo_ilc.service.cli.operator_cmd import connection_settings
    from piezo_ilc.service.zenoh_api.client import COMMAND_TIMEOUT_S, OperatorClient
    from piezo_ilc.service.zenoh_api.errors import DaemonUnreachable

    settings = connection_settings(args)
    timeout = args.timeout if args.timeout is not None else COMMAND_TIMEOUT_S
    told = False
    while True:
        try:
            return OperatorClient(settings, command_timeout_s=timeout)
        except DaemonUnreachable:
            if not told:
                where = ", ".join(settings.connect or settings.listen)
                print(
                    f"piezo-ilc watch: no daemon at {where} yet (or it refused the login); "
                    "waiting, Ctrl-C ends",
                    file=sys.stderr,
                )
                told = True
        if deadline is not None and time.monotonic() >= deadline:
            return None
        time.sleep(RECONNECT_PERIOD_S)


def run(args: argparse.Namespace) -> int:
    from rich.console import Console
    from rich.live import Live

    from piezo_ilc.service.cli.operator_cmd import EXIT_UNREACHABLE, exit_for, fail
    from piezo_ilc.service.zenoh_api.errors import ZenohApiError

    deadline = None if args.duration is None else time.monotonic() + args.duration
    console = Console(width=min(LINE_WIDTH, Console().width))
    try:
        client = connect_when_up(args, deadline)
    except Exception as exc:
        return exit_for(exc)
    if client is None:
        return fail("no daemon came up within --duration", EXIT_UNREACHABLE)
    view = LiveView()
    try:
        with client:
            client.subscribe("status", view.on_payload, view.on_malformed)
            client.subscribe("trial", view.on_payload, view.on_malformed)
            client.watch_liveliness(view.on_alive)
            with Live(view.render(), console=console, refresh_per_second=REFRESH_PER_S) as live:
                while deadline is None or time.monotonic() < deadline:
                    for name in view.unseeded():
                        try:  # the status first: it names the daemon run the history is of
                            view.on_payload(client.status(name))
                            view.seed_history(name, client.history(name, HISTORY_SEED).trials)
                        except ZenohApiError as exc:  # shown, not fatal: the feed may come
                            view.on_malformed(name, exc)
                            view.seed_history(name, [])
                    time.sleep(1.0 / REFRESH_PER_S)
                    live.update(view.render())
    except KeyboardInterrupt:  # Ctrl-C is how a watch ends
        return 0
    except Exception as exc:
        return exit_for(exc)
    return 0
