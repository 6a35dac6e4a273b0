"""`compare`: the five methods side by side, both actuators, constant and varying f_α.

Same plant, same trials, same noise: every method of one (actuator, schedule) cell runs
the same trial seeds, so trial j sees the same noise realisation whatever the method.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass
from typing import TYPE_CHECKING

import numpy as np

from piezo_ilc.service.experiments.common import (
    CONVERGED_MULTIPLE,
    FIG10_FREQUENCIES_HZ,
    REPORT_AFTER,
    TRIAL_COUNT,
    TRIAL_DURATION_S,
    constant_schedule,
    cycling_schedule,
    format_ratio,
    new_figure,
    output_dir,
    save_figure,
)
from piezo_ilc.service.experiments.methods import (
    AlphaDomainILC,
    BinnedCorrection,
    CompensationMethod,
    NoLearning,
    TimeDomainILC,
)
from piezo_ilc.service.experiments.registry import ACTUATORS, ExperimentOptions, ExperimentResult
from piezo_ilc.service.experiments.runner import Campaign, figures_rows, run_side_by_side, write_csv
from piezo_ilc.service.experiments.simulator import PlantSimulator
from piezo_ilc.service.experiments.trial import FAlpha

if TYPE_CHECKING:
    from matplotlib.figure import Figure

METHOD_ORDER = ("nominal", "time-ILC", "binned", "alpha-RBF", "alpha-Fourier+slope")
BIN_COUNT = 1024
RBF_COUNT = 200  # about as many parameters as M = 100 harmonics (200 + slope)
HARMONICS = 100


@dataclass(frozen=True)
class Cell:
    """One (actuator, schedule) block of the comparison."""

    actuator: str
    schedule_name: str
    campaigns: list[Campaign]


def schedules(trial_count: int = TRIAL_COUNT) -> dict[str, list[FAlpha]]:
    """The two f_α schedules: constant 10 Hz, and 1, 10, 21, 17 Hz in blocks of five."""
    return {
        "constant 10 Hz": constant_schedule(trial_count=trial_count),
        "varying 1-21 Hz": cycling_schedule(FIG10_FREQUENCIES_HZ, trial_count),
    }


def make_methods(simulator: PlantSimulator, gain_ratio: float = 1.0) -> list[CompensationMethod]:
    """The five methods, all with the same learning gain γ = gain_ratio / ĉ."""
    from piezo_ilc.service.learning import LearningConfig

    design = simulator.design
    nominal = simulator.nominal_volts
    gain = gain_ratio / design.shear_gain
    return [
        NoLearning(nominal),
        TimeDomainILC(nominal, gain, design.step_size, offset_limit_volts=design.voltage_max),
        BinnedCorrection(nominal, gain, design.step_size, bin_count=BIN_COUNT),
        AlphaDomainILC(
            "alpha-RBF",
            LearningConfig(design=design, learning_gain=gain, harmonics=0,
                           rbf_count=RBF_COUNT, slope=False),
            learn_trend_deviation=True,
        ),
        AlphaDomainILC(
            "alpha-Fourier+slope",
            LearningConfig(design=design, learning_gain=gain, harmonics=HARMONICS, slope=True),
        ),
    ]


def run_cells(
    actuators: Sequence[str],
    seed: int,
    trial_count: int = TRIAL_COUNT,
    duration_s: float = TRIAL_DURATION_S,
    schedule_set: dict[str, list[FAlpha]] | None = None,
) -> list[Cell]:
    """Every method on every (actuator, schedule) cell (``schedules()`` unless given)."""
    cells: list[Cell] = []
    chosen = schedule_set if schedule_set is not None else schedules(trial_count)
    for actuator in actuators:
        simulator = PlantSimulator(actuator)
        for schedule_name, schedule in chosen.items():
            campaigns = run_side_by_side(
                make_methods(simulator), simulator, schedule, duration_s, seed
            )
            cells.append(Cell(actuator, schedule_name, campaigns))
    return cells


ALPHA_METHODS = ("binned", "alpha-RBF", "alpha-Fourier+slope")


@dataclass(frozen=True)
class Conclusion:
    """A statement about the comparison and whether the numbers of this run support it."""

    cell: str
    statement: str
    holds: bool


def _by_name(cell: Cell) -> dict[str, Campaign]:
    return {campaign.method: campaign for campaign in cell.campaigns}


def changed_trials(campaign: Campaign) -> list[int]:
    """Trials (after the first) that run at another f_α than the trial before them."""
    frequencies = campaign.series("f_alpha_hz")
    return [j for j in range(1, frequencies.size) if frequencies[j] != frequencies[j - 1]]


def settled_trials(campaign: Campaign) -> list[int]:
    """Trials j >= 1 that run at the same f_α as trial j − 1."""
    changed = set(changed_trials(campaign))
    return [j for j in range(1, len(campaign.figures)) if j not in changed]


def conclusions(cells: Sequence[Cell]) -> list[Conclusion]:
    """The claims the docs make, each checked against this run's figures."""
    found: list[Conclusion] = []
    for cell in cells:
        name = f"{cell.actuator}, {cell.schedule_name}"
        methods = _by_name(cell)
        nominal = methods["nominal"].floor_ratios()
        for method in ("time-ILC", *ALPHA_METHODS):
            ratios = methods[method].floor_ratios()
            found.append(Conclusion(
                name, f"{method} lowers RMS(e_td) to under half the nominal one by trial 3",
                bool(ratios[3] < 0.5 * nominal[3])))
        for method in ALPHA_METHODS:
            reached = methods[method].trials_to_reach(CONVERGED_MULTIPLE)
            found.append(Conclusion(
                name, f"{method} reaches {CONVERGED_MULTIPLE}× the floor within 3 trials",
                reached is not None and reached <= 3))
        changed = changed_trials(methods["nominal"])
        time_ilc = methods["time-ILC"].floor_ratios()
        if changed:
            worst_alpha = max(float(np.mean(methods[m].floor_ratios()[changed]))
                              for m in ALPHA_METHODS)
            found.append(Conclusion(
                name, "time-ILC is at least 3× worse than every α-domain method right after "
                "each change of f_α", bool(np.mean(time_ilc[changed]) >= 3.0 * worst_alpha)))
        else:
            found.append(Conclusion(
                name, "time-ILC converges to within 2× the floor at constant f_α",
                bool(np.all(time_ilc[3:] < 2.0))))
        settled = settled_trials(methods["nominal"])
        fourier = float(np.mean(methods["alpha-Fourier+slope"].series("rms_error")[settled]))
        others = min(float(np.mean(c.series("rms_error")[settled]))
                     for c in cell.campaigns if c.method != "alpha-Fourier+slope")
        found.append(Conclusion(
            name, "only Fourier+slope removes the slope: its mean RMS(e) over settled trials "
            "is under 0.2× every other method's", bool(fourier < 0.2 * others)))
    return found


def ranking(cell: Cell, after: int = 1) -> list[str]:
    """Methods ordered best first by mean RMS(e_td)/floor over trials ``after``…"""
    scores = {c.method: float(np.mean(c.floor_ratios()[after:])) for c in cell.campaigns}
    return sorted(scores, key=scores.__getitem__)


def summary_table(cells: Sequence[Cell]) -> str:
    """Markdown table: RMS(e_td)/floor after 1, 3, 10, 20 trials, RMS(e), trials to 1.5×."""
    after_columns = " | ".join(f"e_td/floor after {k}" for k in REPORT_AFTER)
    lines = [
        f"| actuator | f_α | method | {after_columns} | mean e_td/floor 1…20 | "
        f"RMS(e) after 20 [nm] | mean RMS(e) settled [nm] | "
        f"trials to {CONVERGED_MULTIPLE}× floor |",
        "|" + "---|" * (7 + len(REPORT_AFTER)),
    ]
    for cell in cells:
        for campaign in cell.campaigns:
            ratios = campaign.floor_ratios()
            rms_error = campaign.series("rms_error")
            last = min(REPORT_AFTER[-1], len(ratios) - 1)
            values = " | ".join(
                format_ratio(float(ratios[k]) if k < len(ratios) else None) for k in REPORT_AFTER
            )
            reached = campaign.trials_to_reach(CONVERGED_MULTIPLE)
            mean_ratio = format_ratio(float(np.mean(ratios[1:])))
            settled = float(np.mean(rms_error[settled_trials(campaign)])) * 1e9
            lines.append(
                f"| {cell.actuator} | {cell.schedule_name} | {campaign.method} | {values} | "
                f"{mean_ratio} | {rms_error[last] * 1e9:.1f} | {settled:.1f} | "
                f"{'never' if reached is None else reached} |"
            )
    return "\n".join(lines)


def plot(cells: Sequence[Cell]) -> Figure:
    """Floor ratio of RMS(e_td) and RMS(e) per trial, one column per cell."""
    figure, axes = new_figure(2, len(cells), 4.2 * len(cells), 7.0)
    for column, cell in enumerate(cells):
        top, bottom = axes[0][column], axes[1][column]
        for campaign in cell.campaigns:
            trials = campaign.series("trial")
            top.semilogy(trials, campaign.floor_ratios(), marker=".", label=campaign.method)
            bottom.semilogy(trials, campaign.series("rms_error") * 1e9, marker=".")
        top.axhline(CONVERGED_MULTIPLE, color="grey", linestyle=":", linewidth=1)
        top.set_title(f"{cell.actuator}, {cell.schedule_name}", fontsize=9)
        top.set_ylabel("RMS(e_td) / noise floor")
        bottom.set_ylabel("RMS(e) [nm]")
        bottom.set_xlabel("trial")
    axes[0][0].legend(fontsize=7)
    return figure


def run(options: ExperimentOptions) -> ExperimentResult:
    """Run the comparison; write ``compare.csv`` and ``compare.png``."""
    actuators = options.actuators or ACTUATORS
    cells = run_cells(actuators, options.seed)
    out = output_dir(options.out_dir)
    rows = []
    for cell in cells:
        rows.extend(
            figures_rows(cell.campaigns, {"actuator": cell.actuator,
                                          "schedule": cell.schedule_name})
        )
    csv_path = write_csv(out / "compare.csv", rows)
    png_path = save_figure(plot(cells), out / "compare.png")
    lines = [summary_table(cells), ""]
    for cell in cells:
        lines.append(
            f"ranking by mean e_td/floor over trials 1-20, {cell.actuator}, "
            f"{cell.schedule_name}: " + " < ".join(ranking(cell))
        )
    lines.append("")
    for conclusion in conclusions(cells):
        mark = "holds" if conclusion.holds else "DOES NOT HOLD"
        lines.append(f"[{mark}] {conclusion.cell}: {conclusion.statement}")
    return ExperimentResult("compare", options.seed, [csv_path], [png_path], "\n".join(lines))
