"""`compare`: the methods side by side, both actuators, constant and varying f_α.

Same plant, same trials, same noise: every method of one (actuator, schedule) cell runs
the same trial seeds, so trial j sees the same noise realisation whatever the method.
"""

from __future__ import annotations

from collections.abc import Callable, Sequence
from dataclasses import dataclass
from typing import TYPE_CHECKING

import numpy as np

from piezo_ilc.service.experiments.common import (
    ACTUATORS,
    CONVERGED_MULTIPLE,
    FIG10_FREQUENCIES_HZ,
    REPORT_AFTER,
    TRIAL_COUNT,
    TRIAL_DURATION_S,
    ExperimentOptions,
    ExperimentResult,
    Progress,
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
    RateAwareILC,
    TimeDomainILC,
)
from piezo_ilc.service.experiments.runner import Campaign, figures_rows, run_side_by_side, write_csv
from piezo_ilc.service.experiments.simulator import PlantSimulator
from piezo_ilc.service.experiments.trial import FAlpha
from piezo_ilc.service.learning import LearningConfig, RateAwareConfig

if TYPE_CHECKING:
    from matplotlib.figure import Figure

METHOD_ORDER = (
    "nominal", "time-ILC", "time-ILC γĉ=0.5", "binned", "alpha-RBF", "alpha-RBF+slope",
    "alpha-Fourier+slope", "rate-aware",
)
TIME_METHODS = ("time-ILC", "time-ILC γĉ=0.5")
ALPHA_METHODS = ("binned", "alpha-RBF", "alpha-RBF+slope", "alpha-Fourier+slope", "rate-aware")
SLOPE_METHODS = ("alpha-RBF+slope", "alpha-Fourier+slope", "rate-aware")

BIN_COUNT = 1024
RBF_COUNT = 200  # about as many parameters as M = 100 harmonics (200 + slope)
HARMONICS = 100
SOFT_GAIN_RATIO = 0.5  # the time-domain ILC also at γĉ = 0.5: it carries less trial noise
SOFT_SETTLING_TRIALS = 5  # (1 − 0.5)^5: γĉ = 0.5 is within 3 % of its end after five trials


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
    """The methods of ``METHOD_ORDER``, all with the learning gain γ = gain_ratio / ĉ (and
    the time-domain ILC once more at γĉ = ``SOFT_GAIN_RATIO``)."""
    design = simulator.design
    nominal = simulator.nominal_volts
    gain = gain_ratio / design.shear_gain
    fourier = LearningConfig(design=design, learning_gain=gain, harmonics=HARMONICS, slope=True)
    return [
        NoLearning(nominal),
        TimeDomainILC(nominal, gain, design.step_size, offset_limit_volts=design.voltage_max),
        TimeDomainILC(nominal, SOFT_GAIN_RATIO / design.shear_gain, design.step_size,
                      offset_limit_volts=design.voltage_max, name="time-ILC γĉ=0.5"),
        BinnedCorrection(nominal, gain, design.step_size, bin_count=BIN_COUNT),
        AlphaDomainILC(
            "alpha-RBF",
            LearningConfig(design=design, learning_gain=gain, harmonics=0,
                           rbf_count=RBF_COUNT, slope=False),
            learn_trend_deviation=True,
        ),
        AlphaDomainILC(
            "alpha-RBF+slope",
            LearningConfig(design=design, learning_gain=gain, harmonics=0,
                           rbf_count=RBF_COUNT, slope=True),
        ),
        AlphaDomainILC("alpha-Fourier+slope", fourier),
        RateAwareILC("rate-aware", RateAwareConfig(fourier)),
    ]


def run_cells(
    actuators: Sequence[str],
    seed: int,
    trial_count: int = TRIAL_COUNT,
    duration_s: float = TRIAL_DURATION_S,
    schedule_set: dict[str, list[FAlpha]] | None = None,
    progress: Progress | None = None,
) -> list[Cell]:
    """Every method on every (actuator, schedule) cell (``schedules()`` unless given)."""
    cells: list[Cell] = []
    chosen = schedule_set if schedule_set is not None else schedules(trial_count)
    total = len(actuators) * len(chosen)
    for actuator in actuators:
        simulator = PlantSimulator(actuator)
        for schedule_name, schedule in chosen.items():
            if progress is not None:
                progress(f"compare: cell {len(cells) + 1}/{total}, {actuator}, {schedule_name}")
            campaigns = run_side_by_side(
                make_methods(simulator), simulator, schedule, duration_s, seed,
                progress=progress,
            )
            cells.append(Cell(actuator, schedule_name, campaigns))
    return cells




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

        def claim(statement: str, holds: bool, name: str = name) -> None:
            found.append(Conclusion(name, statement, bool(holds)))

        nominal = methods["nominal"].floor_ratios()
        for method in (*TIME_METHODS, *ALPHA_METHODS):
            ratios = methods[method].floor_ratios()
            claim(f"{method} lowers RMS(e_td) to under half the nominal one by trial 3",
                  ratios[3] < 0.5 * nominal[3])
        for method in ALPHA_METHODS:
            reached = methods[method].trials_to_reach(CONVERGED_MULTIPLE)
            claim(f"{method} reaches {CONVERGED_MULTIPLE}× the floor within 3 trials",
                  reached is not None and reached <= 3)
        changed = changed_trials(methods["nominal"])
        if changed:
            worst_alpha = max(float(np.mean(methods[m].floor_ratios()[changed]))
                              for m in ALPHA_METHODS)
            for method in TIME_METHODS:
                ratio = float(np.mean(methods[method].floor_ratios()[changed]))
                claim(f"{method} is at least 3× worse than every α-domain method right after "
                      "each change of f_α", ratio >= 3.0 * worst_alpha)
            _rate_aware_claims(methods, claim)
        elif len(nominal) > 2 * SOFT_SETTLING_TRIALS:
            # the second half of the campaign: both have converged by then
            hard, soft = (
                methods[m].floor_ratios()[len(nominal) // 2 :] for m in TIME_METHODS
            )
            claim("time-ILC converges to within 2× the floor at constant f_α, at both gains",
                  bool(np.all(hard < 2.0) and np.all(soft < 2.0)))
            claim("time-ILC at γĉ = 0.5 settles closer to the floor than at γĉ = 1 (it carries "
                  "less of each trial's noise)", float(np.mean(soft)) < float(np.mean(hard)))
        settled = settled_trials(methods["nominal"])
        without_slope = min(
            float(np.mean(c.series("rms_error")[settled]))
            for c in cell.campaigns if c.method not in SLOPE_METHODS
        )
        for method in SLOPE_METHODS:
            with_slope = float(np.mean(methods[method].series("rms_error")[settled]))
            claim(f"{method} removes the slope: its mean RMS(e) over settled trials is under "
                  "0.2× that of every method without a slope term",
                  with_slope < 0.2 * without_slope)
    return found


def _rate_aware_claims(
    methods: dict[str, Campaign], claim: Callable[[str, bool], None]
) -> None:
    """Varying f_α: the rate-aware model is right at a frequency it learned before (the
    return to 1 Hz, trial 20) and one between learned knots (the first 17 Hz trial)."""
    frequencies = methods["nominal"].series("f_alpha_hz")
    error = {m: methods[m].series("rms_error") for m in ("alpha-Fourier+slope", "rate-aware")}
    e_td = {m: methods[m].floor_ratios() for m in ("alpha-Fourier+slope", "rate-aware")}
    last = len(frequencies) - 1
    if last >= 20 and frequencies[last] == frequencies[0]:
        fourier, rate_aware = error["alpha-Fourier+slope"][last], error["rate-aware"][last]
        claim("rate-aware: back at the first frequency (trial 20) RMS(e) is under 0.2× "
              "Fourier+slope's", rate_aware < 0.2 * fourier)
        claim("rate-aware: back at the first frequency its RMS(e_td) is at most "
              "Fourier+slope's (the α-periodic part depends on f_α too)",
              e_td["rate-aware"][last] <= e_td["alpha-Fourier+slope"][last])
    between = [
        j for j in changed_trials(methods["nominal"])
        if frequencies[:j].min() < frequencies[j] < frequencies[:j].max()
    ]
    for j in between:
        claim(f"rate-aware: trial {j} at {frequencies[j]:g} Hz, never visited but between "
              "learned frequencies, has RMS(e) under 0.2× Fourier+slope's",
              error["rate-aware"][j] < 0.2 * error["alpha-Fourier+slope"][j])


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
    cells = run_cells(actuators, options.seed, progress=options.progress)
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
