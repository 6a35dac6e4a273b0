"""PNG report of one actuator's learning from the ledger (analogues of the paper's figures).

On top, the result in words (RMS(e_td) first -> last against the noise floor, the latest
RMS(e) per step frequency, campaigns and refused updates). Panels: (a) RMS(e) and
RMS(e_td) per trial with each trial's f_alpha, refused updates and campaign starts
marked; (b) e_td
versus alpha and (c) versus time for chosen trials (it lines up in alpha, not in time);
(d) alpha versus time of those trials; (e, f) the learned shear waveforms s1, s2 against
the nominal ones, with the contact regions shaded (group 1 only, group 2 only, both);
(g) the moves (final RMS and overshoot per target, when given) and (h) the windows of
normal operation learned from (RMS per window, with its |f_alpha|).

Trials are numbered from 1 in ledger order (service/trial_numbers.py): with one campaign
the numbers the console, ``status`` and ``history`` show. Angles are in cycles (one
commutation cycle = 2π rad) on every panel.
"""

from __future__ import annotations

import dataclasses
import math
import sqlite3
import textwrap
from collections.abc import Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import numpy.typing as npt

from piezo_ilc.service.ledger import Ledger, LedgerError, RawSamples, WindowKind
from piezo_ilc.service.trial_numbers import trial_index_of, trial_number

DEFAULT_METRES_PER_COUNT = 0.5e-6 / 4096  # encoder convention (docs/architecture.md)
TRIALS_SHOWN = 3  # trials drawn in the alpha/time panels when none are chosen
FIGURE_DPI = 110
TITLE_COLUMNS = 150  # the summary's lines are wrapped to the figure's width
NO_MOVES = "no moves given (the demo's operating phase draws them)"

FloatArray = npt.NDArray[np.float64]


class ReportError(ValueError):
    """The ledger cannot produce a report (missing file, no trials, unknown actuator)."""


@dataclass(frozen=True)
class MoveSummary:
    """One move of the operating phase as the report draws it (metres, seconds)."""

    target_m: float
    final_rms_m: float
    overshoot_m: float
    settle_s: float


@dataclass(frozen=True)
class TrialSeries:
    """One trial's raw samples turned into error and e_td."""

    index: int  # the trial's number, from 1 (panel (a)'s axis)
    label: str  # how the legends name it
    frequency_hz: float
    time_s: FloatArray
    alpha: FloatArray
    error: FloatArray
    trend_deviation: FloatArray


@dataclass(frozen=True)
class ReportData:
    actuator: str
    trial_numbers: list[int]
    rms_error: FloatArray
    rms_trend_deviation: FloatArray
    frequency_hz: FloatArray
    update_applied: list[bool]
    series: list[TrialSeries]
    alpha_grid: FloatArray | None
    nominal_volts: FloatArray | None
    learned_volts: FloatArray | None
    contact: npt.NDArray[np.bool_] | None
    learned_iteration: int | None
    campaign_ids: list[int] = field(default_factory=list)  # per trial, in trial order
    notes: list[str] = field(default_factory=list)  # more results to state (e.g. moves)
    moves: list[MoveSummary] = field(default_factory=list)  # the operating phase, if given
    moves_note: str = NO_MOVES  # what panel (g) says when there are no moves
    window_frequency_hz: FloatArray = field(default_factory=lambda: np.zeros(0))
    window_rms_error: FloatArray = field(default_factory=lambda: np.zeros(0))
    window_rms_trend_deviation: FloatArray = field(default_factory=lambda: np.zeros(0))


def ledger_actuators(path: Path) -> list[str]:
    """Actuators that have trials in the ledger at ``path`` (read-only)."""
    try:
        conn = sqlite3.connect(f"file:{path}?mode=ro", uri=True)
        try:
            rows = conn.execute("SELECT DISTINCT actuator FROM trials ORDER BY actuator")
            return [str(r[0]) for r in rows]
        finally:
            conn.close()
    except sqlite3.Error as exc:
        raise ReportError(f"{path} is not a readable ledger: {exc}") from exc


def _series(
    index: int, label: str, frequency: float, raw: RawSamples, step_size: float, mpc: float
) -> TrialSeries | None:
    from piezo_ilc.service.learning import tracking_error, trend_deviation

    if raw.alpha.size < 3:
        return None
    position = raw.counts.astype(np.float64) * mpc
    try:
        error = tracking_error(raw.alpha, position, step_size)
        deviation = trend_deviation(raw.alpha, error)
    except ValueError:
        return None
    return TrialSeries(index, label, frequency, raw.time_s - raw.time_s[0], raw.alpha, error,
                       deviation)


def _pick(indices: list[int], count: int) -> list[int]:
    """First, last and evenly spaced ones between."""
    if len(indices) <= count:
        return indices
    positions = np.linspace(0, len(indices) - 1, count).round().astype(int)
    return [indices[int(p)] for p in sorted(set(positions.tolist()))]


def load_report_data(
    ledger_path: str | Path,
    actuator: str | None = None,
    trials: list[int] | None = None,
    metres_per_count: float = DEFAULT_METRES_PER_COUNT,
) -> ReportData:
    """Read everything the report draws; ``trials`` are trial numbers (ledger order, from 1).

    The ledger stores encoder counts; ``metres_per_count`` turns them into position.
    """
    from piezo_ilc.service.learning import (
        LearningState,
        RateAwareLearner,
        RateAwareState,
        SingleTableState,
        migrate_single_table,
    )
    from piezo_ilc.service.learning_config import LearningSettings

    path = Path(ledger_path)
    if not path.is_file():
        raise ReportError(f"no ledger at {path}")
    names = ledger_actuators(path)
    if not names:
        raise ReportError(f"{path} holds no trials yet")
    if actuator is None:
        actuator = names[0]
    elif actuator not in names:
        raise ReportError(f"{path} has no trials of {actuator!r} (has: {', '.join(names)})")
    try:
        ledger = Ledger(path, read_only=True)
    except LedgerError as exc:
        raise ReportError(f"cannot open ledger {path}: {exc}") from exc
    try:
        # the campaigns' trials (the windows of normal operation are no calibration)
        rows = ledger.trial_rows(actuator, kind=WindowKind.CAMPAIGN)
        stored = ledger.latest_state(actuator)
        settings = (
            LearningSettings.model_validate_json(stored.config_json)
            if stored is not None
            else LearningSettings()
        )
        learner = RateAwareLearner(settings.to_rate_aware_config())
        step_size = float(learner.learning.design.step_size)
        rms, rms_td, freq, applied, campaigns = [], [], [], [], []
        for row in rows:
            # operation windows (no campaign) are drawn with campaign -1
            campaigns.append(-1 if row.campaign_id is None else int(row.campaign_id))
            rms.append(math.nan if row.metrics is None else row.metrics.rms_error_m)
            rms_td.append(math.nan if row.metrics is None else row.metrics.rms_trend_deviation_m)
            freq.append(row.mean_step_frequency_hz)
            applied.append(row.update_applied)
        with_raw = [i for i, row in enumerate(rows) if ledger.raw_samples(row.id) is not None]
        chosen = (_pick(with_raw, TRIALS_SHOWN) if trials is None
                  else [_checked_index(n, len(rows)) for n in trials])
        several = len(set(campaigns)) > 1
        series = []
        for position in chosen:
            number, row = trial_number(position), rows[position]
            raw = ledger.raw_samples(row.id)
            if raw is None:
                raise ReportError(f"trial {number} has no raw samples (pruned by retention)")
            label = f"trial {number}" + (
                f" (campaign {row.campaign_id} trial {trial_number(row.trial_index)})"
                if several else "")
            made = _series(number, label, freq[position], raw, step_size, metres_per_count)
            if made is not None:
                series.append(made)
        windows = ledger.trial_rows(actuator, kind=WindowKind.OPERATION)
        nominal = learner.nominal
        # the learned tables drawn are those the board runs at the last trial's f_alpha
        learned = None
        if stored is not None and freq:
            try:
                state = RateAwareState.from_json(stored.state_json, learner.config)
            except SingleTableState:  # a ledger of the first release: its one table
                single = LearningState.from_json(stored.state_json, learner.learning)
                state = migrate_single_table(single, freq[-1], learner.config)
            learned = learner.tables_at(state, freq[-1])
    finally:
        ledger.close()
    length = nominal.volts.shape[1]

    def window_metric(name: str) -> FloatArray:
        return np.asarray([math.nan if w.metrics is None else getattr(w.metrics, name)
                           for w in windows], dtype=np.float64)

    return ReportData(
        actuator=actuator,
        trial_numbers=[trial_number(i) for i in range(len(rows))],
        rms_error=np.asarray(rms, dtype=np.float64),
        rms_trend_deviation=np.asarray(rms_td, dtype=np.float64),
        frequency_hz=np.asarray(freq, dtype=np.float64),
        update_applied=applied,
        series=series,
        alpha_grid=2 * np.pi * np.arange(length) / length,
        nominal_volts=np.asarray(nominal.volts, dtype=np.float64),
        learned_volts=None if learned is None else np.asarray(learned.volts, dtype=np.float64),
        contact=np.asarray(nominal.contact, dtype=np.bool_),
        learned_iteration=None if stored is None else stored.iteration,
        campaign_ids=campaigns,
        window_frequency_hz=np.asarray([abs(w.mean_step_frequency_hz) for w in windows],
                                       dtype=np.float64),
        window_rms_error=window_metric("rms_error_m"),
        window_rms_trend_deviation=window_metric("rms_trend_deviation_m"),
    )


def _checked_index(number: int, count: int) -> int:
    """The row position of trial ``number`` (from 1), ReportError when there is none."""
    if not 1 <= number <= count:
        raise ReportError(f"trial {number} does not exist (1…{count})")
    return trial_index_of(number)


def noise_floor_m(series: TrialSeries) -> float:
    """The measurement noise of one trial, from sample-to-sample differences of e_td.

    For white noise of deviation sigma, consecutive differences have deviation
    sqrt(2)*sigma, while the alpha-periodic part changes little between two samples;
    RMS(e_td) cannot fall below sigma, so this is its floor.
    """
    steps = np.diff(series.trend_deviation)
    return math.sqrt(float(np.mean(steps**2)) / 2.0) if steps.size else math.nan


def summary_lines(data: ReportData) -> list[str]:
    """The result in words, as the report states it on the picture."""
    nm = 1e9
    lines = []
    finite = [
        (i, v)
        for i, v in zip(data.trial_numbers, data.rms_trend_deviation, strict=True)
        if math.isfinite(v)
    ]
    floor = noise_floor_m(data.series[-1]) if data.series else math.nan
    floor_text = f"; noise floor ≈ {floor * nm:.2f} nm" if math.isfinite(floor) else ""
    if finite:
        (i0, first), (i1, last) = finite[0], finite[-1]
        ratio = f" ({first / last:.1f}× lower)" if last > 0 else ""
        lines.append(
            f"RMS(e_td): trial {i0} {first * nm:.2f} nm → trial {i1} {last * nm:.2f} nm"
            f"{ratio}{floor_text}"
        )
    groups = group_by_frequency(
        data.frequency_hz.tolist(), data.rms_error.tolist(), data.rms_trend_deviation.tolist()
    )
    if groups:
        lines.append(
            "latest RMS(e) per f_α: "
            + ", ".join(f"{g.frequency_hz:.3g} Hz {g.last_rms_error_m * nm:.2f} nm" for g in groups)
        )
    refused = sum(not ok for ok in data.update_applied)
    campaigns = len(set(data.campaign_ids))
    lines.append(
        f"{len(data.trial_numbers)} trials in {campaigns} campaign(s), {refused} update(s) refused"
    )
    return lines


def _shade_contact(
    ax: Any, alpha: FloatArray, contact: npt.NDArray[np.bool_], color: str, label: str
) -> None:
    """Shade the alpha intervals where ``contact`` is true (one legend entry)."""
    edges = np.flatnonzero(np.diff(np.concatenate(([0], contact.astype(int), [0]))))
    step = alpha[1] - alpha[0]
    for number, (start, stop) in enumerate(zip(edges[0::2], edges[1::2], strict=True)):
        ax.axvspan(
            alpha[start],
            alpha[stop - 1] + step,
            color=color,
            alpha=0.18,
            label=label if number == 0 else None,
            linewidth=0,
        )


CONTACT_SHADES = (("tab:blue", "group 1 only in contact"),
                  ("tab:orange", "group 2 only in contact"),
                  ("tab:purple", "both groups in contact"))
"""The three contact regions of the shear panels; each has its own legend entry."""


def contact_regions(contact: npt.NDArray[np.bool_]) -> list[npt.NDArray[np.bool_]]:
    """Group 1 only, group 2 only, both: disjoint masks over the table entries."""
    one, two = contact[0].astype(bool), contact[1].astype(bool)
    return [one & ~two, two & ~one, one & two]


SERIES_COLOURS = ("tab:blue", "tab:orange", "tab:green", "tab:purple", "tab:brown", "tab:red")
"""Strong, distinct colours for the chosen trials (no pale end of a colour map)."""


def _legend_below(ax: Any, columns: int = 3) -> None:
    """The legend under the axes, outside the data."""
    handles, labels = ax.get_legend_handles_labels()
    if handles:
        ax.legend(
            handles,
            labels,
            loc="upper center",
            bbox_to_anchor=(0.5, -0.16),
            ncol=columns,
            fontsize="small",
            frameon=False,
        )


def render_report(data: ReportData, out_png: str | Path) -> Path:
    """Draw the summary and the six panels to ``out_png`` (Agg backend: no display needed)."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    from matplotlib.ticker import MaxNLocator

    out = Path(out_png)
    out.parent.mkdir(parents=True, exist_ok=True)
    fig, axes = plt.subplots(4, 2, figsize=(13, 17.5), constrained_layout=True)
    title = f"piezo-ilc: alpha-domain learning of actuator {data.actuator!r}"
    lines = [wrapped for line in [title, *summary_lines(data), *data.notes]
             for wrapped in textwrap.wrap(line, TITLE_COLUMNS, subsequent_indent="  ")]
    fig.suptitle("\n".join(lines), x=0.02, ha="left", fontsize=11)
    nm = 1e9
    trials = np.asarray(data.trial_numbers)

    ax = axes[0, 0]
    ax.semilogy(trials, data.rms_error * nm, "o-", color="tab:blue", label="RMS(e)")
    ax.semilogy(trials, data.rms_trend_deviation * nm, "s-", color="tab:red", label="RMS(e_td)")
    ax.set_xlabel("trial (from 1, in ledger order)")
    ax.set_ylabel("RMS [nm]")
    ax.set_title("(a) error per trial, f_alpha marked")
    ax.grid(True, which="both", alpha=0.3)
    ax.xaxis.set_major_locator(MaxNLocator(integer=True))
    twin = ax.twinx()
    twin.step(trials, data.frequency_hz, where="mid", color="grey", alpha=0.7, label="f_alpha")
    twin.set_ylabel("f_alpha [Hz]")
    refused = [t for t, ok in zip(trials, data.update_applied, strict=True) if not ok]
    for number, t in enumerate(refused):  # refused updates (lost samples, divergence): marked
        ax.axvline(
            t,
            color="red",
            alpha=0.4,
            linestyle=":",
            label="update refused" if number == 0 else None,
        )
    campaigns = data.campaign_ids
    starts = [i for i in range(1, len(campaigns)) if campaigns[i] != campaigns[i - 1]]
    for number, t in enumerate(starts):
        ax.axvline(
            data.trial_numbers[t] - 0.5,
            color="black",
            alpha=0.6,
            linestyle="--",
            label="new campaign" if number == 0 else None,
        )
    lines = ax.get_legend_handles_labels()
    twin_lines = twin.get_legend_handles_labels()
    ax.legend(
        lines[0] + twin_lines[0],
        lines[1] + twin_lines[1],
        loc="upper center",
        bbox_to_anchor=(0.5, -0.16),
        ncol=5,
        fontsize="small",
        frameon=False,
    )

    for position, s in enumerate(data.series):
        color = SERIES_COLOURS[position % len(SERIES_COLOURS)]
        label = f"{s.label} ({s.frequency_hz:.3g} Hz)"
        # Wrapped alpha: a disturbance reproducible in alpha lines up cycle over cycle.
        axes[0, 1].plot(
            np.mod(s.alpha / (2 * np.pi), 1.0),
            s.trend_deviation * nm,
            ".",
            color=color,
            markersize=1.0,
            label=label,
        )
        axes[1, 0].plot(s.time_s, s.trend_deviation * nm, color=color, lw=0.8, label=label)
        axes[1, 1].plot(
            s.time_s, (s.alpha - s.alpha[0]) / (2 * np.pi), color=color, lw=1.2, label=label
        )
    axes[0, 1].set(
        xlabel="alpha mod 1 cycle [cycles]",
        ylabel="e_td [nm]",
        xlim=(0, 1),
        title="(b) trend deviation versus alpha",
    )
    axes[1, 0].set(
        xlabel="time in trial [s]", ylabel="e_td [nm]", title="(c) trend deviation versus time"
    )
    axes[1, 1].set(
        xlabel="time in trial [s]", ylabel="alpha − alpha₀ [cycles]", title="(d) alpha versus time"
    )
    for ax in (axes[0, 1], axes[1, 0], axes[1, 1]):
        ax.grid(True, alpha=0.3)
        _legend_below(ax)
    if data.series:  # markers of (b) are dots: show them larger in its legend
        legend = axes[0, 1].get_legend()
        for handle in legend.legend_handles if legend is not None else []:
            handle.set_markersize(8)

    for column, (channel, name) in enumerate(((2, "s1"), (3, "s2"))):
        ax = axes[2, column]
        if data.alpha_grid is None or data.nominal_volts is None or data.contact is None:
            ax.set_axis_off()
            continue
        grid = data.alpha_grid / (2 * np.pi)  # cycles, as panels (b) and (d)
        for (colour, text), region in zip(CONTACT_SHADES, contact_regions(data.contact),
                                          strict=True):
            _shade_contact(ax, grid, region, colour, text)
        ax.plot(grid, data.nominal_volts[channel], "k--", lw=1.0, label=f"nominal {name}")
        if data.learned_volts is not None:
            ax.plot(
                grid,
                data.learned_volts[channel],
                "tab:red",
                lw=1.2,
                label=f"learned {name} (iteration {data.learned_iteration})",
            )
        ax.set(
            xlabel="alpha [cycles]",
            ylabel="voltage [V]",
            xlim=(0, 1),
            title=f"({'ef'[column]}) shear waveform {name}",
        )
        ax.grid(True, alpha=0.3)
        _legend_below(ax, columns=3)
    _draw_moves(axes[3, 0], data.moves, data.moves_note)
    _draw_windows(axes[3, 1], data)
    fig.savefig(out, dpi=FIGURE_DPI)
    plt.close(fig)
    return out


def _draw_moves(ax: Any, moves: Sequence[MoveSummary], note: str) -> None:
    """(g): final RMS and overshoot of each move, by target (``note`` when there are none)."""
    ax.set_title("(g) moves: final RMS and overshoot per target")
    if not moves:
        ax.text(0.5, 0.5, textwrap.fill(note, 60), ha="center", va="center",
                transform=ax.transAxes, color="grey")
        ax.set_axis_off()
        return
    positions = np.arange(len(moves))
    ax.bar(positions - 0.2, [m.final_rms_m * 1e9 for m in moves], 0.4, color="tab:blue",
           label="final RMS(y − target) [nm]")
    ax.bar(positions + 0.2, [m.overshoot_m * 1e9 for m in moves], 0.4, color="tab:red",
           label="overshoot [nm]")
    ax.set_xticks(positions, [f"{m.target_m * 1e6:+g}" for m in moves])
    ax.set(xlabel="target [µm], in move order", ylabel="[nm]")
    unsettled = [i for i, m in enumerate(moves) if not math.isfinite(m.settle_s)]
    for number, i in enumerate(unsettled):
        ax.axvline(i, color="black", linestyle=":",
                   label="did not settle" if number == 0 else None)
    ax.grid(True, axis="y", alpha=0.3)
    _legend_below(ax, columns=3)


def _draw_windows(ax: Any, data: ReportData) -> None:
    """(h): the windows of normal operation learned from, in order, with their |f_alpha|."""
    ax.set_title("(h) operation: RMS per window walked in moves")
    count = data.window_frequency_hz.size
    if count == 0:
        ax.text(0.5, 0.5, "no windows of normal operation in the ledger", ha="center",
                va="center", transform=ax.transAxes, color="grey")
        ax.set_axis_off()
        return
    windows = np.arange(1, count + 1)
    nm = 1e9
    ax.semilogy(windows, data.window_rms_error * nm, "o", color="tab:blue", ms=3,
                label="RMS(e)")
    ax.semilogy(windows, data.window_rms_trend_deviation * nm, "s", color="tab:red", ms=3,
                label="RMS(e_td)")
    ax.set(xlabel="window, in order (from 1)", ylabel="RMS [nm]")
    ax.grid(True, which="both", alpha=0.3)
    twin = ax.twinx()
    twin.plot(windows, data.window_frequency_hz, ".", color="grey", label="|f_alpha|")
    twin.set_ylabel("|f_alpha| [Hz]")
    lines, twin_lines = ax.get_legend_handles_labels(), twin.get_legend_handles_labels()
    ax.legend(lines[0] + twin_lines[0], lines[1] + twin_lines[1], loc="upper center",
              bbox_to_anchor=(0.5, -0.16), ncol=3, fontsize="small", frameon=False)


def build_report(
    ledger_path: str | Path,
    out_png: str | Path,
    actuator: str | None = None,
    trials: list[int] | None = None,
    notes: Sequence[str] = (),
    moves: Sequence[MoveSummary] = (),
    moves_note: str = NO_MOVES,
) -> Path:
    """Load from the ledger and render; returns the PNG path (``notes``: more results to
    state under the summary, e.g. the demo's moves; ``moves``: drawn in panel (g), or
    ``moves_note`` there when there are none)."""
    data = load_report_data(ledger_path, actuator, trials)
    return render_report(
        dataclasses.replace(data, notes=[*data.notes, *notes], moves=list(moves),
                            moves_note=moves_note), out_png)


@dataclass(frozen=True)
class FrequencyGroup:
    """The trials of one step frequency (their mean f_alpha to 3 significant digits)."""

    frequency_hz: float
    rms_error_m: list[float]  # per trial, in trial order (NaN where a trial has no metrics)
    rms_trend_deviation_m: list[float]

    @property
    def trials(self) -> int:
        return len(self.rms_error_m)

    @property
    def last_rms_error_m(self) -> float:
        return _last_finite(self.rms_error_m)

    @property
    def last_rms_trend_deviation_m(self) -> float:
        return _last_finite(self.rms_trend_deviation_m)

    @property
    def first_rms_trend_deviation_m(self) -> float:
        finite = [v for v in self.rms_trend_deviation_m if math.isfinite(v)]
        return finite[0] if finite else math.nan


def _last_finite(values: list[float]) -> float:
    finite = [v for v in values if math.isfinite(v)]
    return finite[-1] if finite else math.nan


def frequency_key(frequency_hz: float) -> str:
    """Trials whose mean f_alpha agree to 3 significant digits are one group."""
    return f"{frequency_hz:.3g}"


def group_by_frequency(
    frequency_hz: Sequence[float],
    rms_error_m: Sequence[float],
    rms_trend_deviation_m: Sequence[float],
) -> list[FrequencyGroup]:
    """Trials grouped by their mean step frequency, lowest frequency first.

    RMS(e) depends on f_alpha (the effective step size does), so a calibration shows it
    per frequency next to RMS(e_td); the latest trial of a group says where it stands.
    """
    groups: dict[str, tuple[list[float], list[float], list[float]]] = {}
    for f, e, td in zip(frequency_hz, rms_error_m, rms_trend_deviation_m, strict=True):
        freqs, errors, deviations = groups.setdefault(frequency_key(f), ([], [], []))
        freqs.append(f)
        errors.append(e)
        deviations.append(td)
    made = [
        FrequencyGroup(float(np.mean(freqs)), errors, deviations)
        for freqs, errors, deviations in groups.values()
    ]
    return sorted(made, key=lambda g: g.frequency_hz)
