"""`rate`: one table against the rate-aware model, over the whole 1–21 Hz range.

Both learn from the paper's 20-trial campaign (1, 10, 21, 17 Hz, five trials each,
γĉ = 1, the same trials and noise). Then, without learning, each runs one trial at every
frequency of ``EVALUATION_FREQUENCIES_HZ`` (1, 10, 17, 21 Hz were learned, the others
never visited) and a 1 → 21 Hz ramp; the figure plots RMS(e) and RMS(e_td) over their
noise floors against f_α. Walking backwards is measured too: the forward model mirrored
(what a direction without knots runs), the nominal tables, and knots learned backwards.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import TYPE_CHECKING

import numpy as np

from piezo_ilc.service.experiments.common import (
    FIG10_FREQUENCIES_HZ,
    TRIAL_COUNT,
    TRIAL_DURATION_S,
    ExperimentOptions,
    ExperimentResult,
    cycling_schedule,
    new_figure,
    output_dir,
    save_figure,
)
from piezo_ilc.service.experiments.methods import AlphaDomainILC, RateAwareILC
from piezo_ilc.service.experiments.runner import (
    Campaign,
    NoiseFloors,
    TrialFigures,
    evaluate,
    figures_rows,
    run_campaign,
    trial_seed,
    write_csv,
)
from piezo_ilc.service.experiments.simulator import PlantSimulator
from piezo_ilc.service.experiments.trial import Command, FAlpha, FloatArray
from piezo_ilc.service.learning import LearningConfig, RateAwareConfig

if TYPE_CHECKING:
    from matplotlib.figure import Figure

CAMPAIGN_TRIALS = TRIAL_COUNT - 1  # the paper's 20 trials: 1, 10, 21, 17 Hz, five each
EVALUATION_FREQUENCIES_HZ = (1.0, 2.0, 3.0, 5.0, 7.0, 10.0, 12.0, 14.0, 17.0, 19.0, 21.0)
RAMP_DURATION_S = 2.0
RAMP_START_HZ, RAMP_END_HZ = 1.0, 21.0
EVALUATION_SEED_OFFSET = 100  # evaluation trial i uses trial seed 100 + i
BACKWARD_HZ = -10.0
BACKWARD_TRIALS = 5
ONE_TABLE, RATE_AWARE = "one table", "rate-aware"


def ramp_profile(t: FloatArray) -> FloatArray:
    """f_α rising linearly from 1 to 21 Hz over ``RAMP_DURATION_S``."""
    frequency: FloatArray = RAMP_START_HZ + (RAMP_END_HZ - RAMP_START_HZ) * t / RAMP_DURATION_S
    return frequency


def methods(
    simulator: PlantSimulator, gain_ratio: float = 1.0
) -> tuple[AlphaDomainILC, RateAwareILC]:
    """The paper's learner (Fourier M = 100 + slope, one table) and the rate-aware one."""
    config = LearningConfig(
        design=simulator.design, learning_gain=gain_ratio / simulator.design.shear_gain
    )
    return AlphaDomainILC(ONE_TABLE, config), RateAwareILC(RATE_AWARE, RateAwareConfig(config))


@dataclass(frozen=True)
class RateStudy:
    """Campaigns, evaluations and the ramp of both methods."""

    actuator: str
    campaigns: dict[str, Campaign]
    evaluation: dict[str, list[TrialFigures]]  # per method, one per evaluation frequency
    ramp: dict[str, TrialFigures]
    learned_hz: tuple[float, ...]
    method_objects: tuple[AlphaDomainILC, RateAwareILC]


def study(
    actuator: str | PlantSimulator,
    seed: int,
    frequencies_hz: tuple[float, ...] = EVALUATION_FREQUENCIES_HZ,
    duration_s: float = TRIAL_DURATION_S,
    options: ExperimentOptions | None = None,
) -> RateStudy:
    """Learn the campaign with both methods, then evaluate them (nothing learned)."""
    simulator = actuator if isinstance(actuator, PlantSimulator) else PlantSimulator(actuator)
    floors = NoiseFloors(simulator)
    schedule: list[FAlpha] = list(cycling_schedule(FIG10_FREQUENCIES_HZ, CAMPAIGN_TRIALS))
    pair = methods(simulator)
    progress = options.progress if options is not None else None
    campaigns = {
        m.name: run_campaign(m, simulator, schedule, duration_s, seed, (), floors, None, progress)
        for m in pair
    }
    evaluation: dict[str, list[TrialFigures]] = {m.name: [] for m in pair}
    ramp: dict[str, TrialFigures] = {}
    for method in pair:
        command = method.command(0)
        for i, f in enumerate(frequencies_hz):
            s = trial_seed(seed, EVALUATION_SEED_OFFSET + i)
            figures, _ = evaluate(command, simulator, f, duration_s, s, floors, method.name, i)
            evaluation[method.name].append(figures)
        s = trial_seed(seed, EVALUATION_SEED_OFFSET + len(frequencies_hz))
        ramp[method.name], _ = evaluate(
            command, simulator, ramp_profile, RAMP_DURATION_S, s, floors, method.name, -1
        )
        if options is not None:
            options.report(f"rate: {method.name} evaluated at {len(frequencies_hz)} "
                           "frequencies and on the ramp")
    learned = tuple(sorted({float(f) for f in schedule if not callable(f)}))
    return RateStudy(simulator.name, campaigns, evaluation, ramp, learned, pair)


@dataclass(frozen=True)
class BackwardFigures:
    """RMS(e)/floor and RMS(e_td)/floor walking backwards at ``BACKWARD_HZ``."""

    case: str
    error_ratio: float
    trend_deviation_ratio: float


def backward_study(
    result: RateStudy, seed: int, duration_s: float = TRIAL_DURATION_S
) -> list[BackwardFigures]:
    """Walking backwards with the forward-learned model (mirrored), the nominal tables, and
    after ``BACKWARD_TRIALS`` trials learned backwards (knots of their own)."""
    simulator = PlantSimulator(result.actuator)
    floors = NoiseFloors(simulator)
    rate_aware = result.method_objects[1]
    found: list[BackwardFigures] = []
    evaluation_seed = trial_seed(seed, EVALUATION_SEED_OFFSET + 50)

    def measure(case: str, method: RateAwareILC | None) -> None:
        command = Command(simulator.nominal_volts) if method is None else method.command(0)
        figures, _ = evaluate(command, simulator, BACKWARD_HZ, duration_s, evaluation_seed, floors)
        found.append(BackwardFigures(case, figures.error_floor_ratio, figures.floor_ratio))

    measure("nominal tables", None)
    measure("forward knots mirrored (no backward knots)", rate_aware)
    learner = RateAwareILC("backward", rate_aware.learner.config)
    learner.state = rate_aware.state
    for j in range(BACKWARD_TRIALS):
        data = simulator.run(learner.command(0), BACKWARD_HZ, duration_s,
                             trial_seed(seed, EVALUATION_SEED_OFFSET + 60 + j))
        learner.learn(data)
    measure(f"after {BACKWARD_TRIALS} trials learned backwards", learner)
    return found


def summary_table(result: RateStudy, frequencies_hz: tuple[float, ...]) -> str:
    """Markdown: per frequency RMS(e), RMS(e_td), floors and ratios of both methods."""
    lines = [
        "| f_α [Hz] | visited | floor e_td [nm] | floor e [nm] | one table RMS(e) [nm] | "
        "ratio | one table RMS(e_td) [nm] | ratio | rate-aware RMS(e) [nm] | ratio | "
        "rate-aware RMS(e_td) [nm] | ratio |",
        "|" + "---|" * 12,
    ]
    rows = [
        (f"{f:g}", "yes" if f in result.learned_hz else "no", i)
        for i, f in enumerate(frequencies_hz)
    ]
    for label, visited, i in [*rows, ("ramp 1→21", "—", -1)]:
        one = result.evaluation[ONE_TABLE][i] if i >= 0 else result.ramp[ONE_TABLE]
        rate = result.evaluation[RATE_AWARE][i] if i >= 0 else result.ramp[RATE_AWARE]
        lines.append(
            f"| {label} | {visited} | {one.noise_floor * 1e9:.3f} | {one.error_floor * 1e9:.3f} | "
            f"{one.rms_error * 1e9:.2f} | {one.error_floor_ratio:.2f} | "
            f"{one.rms_trend_deviation * 1e9:.3f} | {one.floor_ratio:.2f} | "
            f"{rate.rms_error * 1e9:.2f} | {rate.error_floor_ratio:.2f} | "
            f"{rate.rms_trend_deviation * 1e9:.3f} | {rate.floor_ratio:.2f} |"
        )
    return "\n".join(lines)


def plot(result: RateStudy, frequencies_hz: tuple[float, ...]) -> Figure:
    """RMS(e)/floor and RMS(e_td)/floor against f_α: learned (filled) and unvisited (open)
    frequencies, one table against rate-aware, the ramp as a dashed level."""
    figure, axes = new_figure(1, 2, 11.0, 4.2)
    f = np.array(frequencies_hz)
    learned = np.isin(f, np.array(result.learned_hz))
    for axis, attribute, title in (
        (axes[0][0], "error_floor_ratio", "RMS(e) / its floor"),
        (axes[0][1], "floor_ratio", "RMS(e_td) / its floor"),
    ):
        for name, colour in ((ONE_TABLE, "tab:red"), (RATE_AWARE, "tab:blue")):
            values = np.array([getattr(x, attribute) for x in result.evaluation[name]])
            axis.plot(f, values, "-", color=colour, linewidth=1, label=name)
            axis.plot(f[learned], values[learned], "o", color=colour)
            axis.plot(f[~learned], values[~learned], "o", color=colour, fillstyle="none")
            axis.axhline(getattr(result.ramp[name], attribute), color=colour, linestyle="--",
                         linewidth=0.8)
        axis.set_yscale("log")
        axis.set_xlabel("f_α [Hz]  (filled: learned, open: never visited; dashed: 1→21 Hz ramp)")
        axis.set_title(f"{result.actuator}: {title}", fontsize=9)
        axis.grid(True, which="both", linewidth=0.3)
    axes[0][0].axhline(3.0, color="grey", linestyle=":", linewidth=1)
    axes[0][1].axhline(1.2, color="grey", linestyle=":", linewidth=1)
    axes[0][0].legend(fontsize=8)
    return figure


def run(options: ExperimentOptions) -> ExperimentResult:
    actuator = options.actuators[0] if options.actuators else "default"
    result = study(actuator, options.seed, options=options)
    backward = backward_study(result, options.seed)
    out = output_dir(options.out_dir)
    context = {"actuator": result.actuator}
    rows = figures_rows(result.campaigns.values(), {**context, "part": "campaign"})
    rows += figures_rows(
        [Campaign(name, figures) for name, figures in result.evaluation.items()],
        {"actuator": result.actuator, "part": "evaluation"},
    )
    rows += figures_rows(
        [Campaign(name, [figures]) for name, figures in result.ramp.items()],
        {"actuator": result.actuator, "part": "ramp"},
    )
    csv_path = write_csv(out / "rate.csv", rows)
    png_path = save_figure(plot(result, EVALUATION_FREQUENCIES_HZ), out / "rate.png")
    knots = [k.frequency_hz for k in result.method_objects[1].state.knots]
    lines = [
        summary_table(result, EVALUATION_FREQUENCIES_HZ),
        "",
        f"rate-aware knots after the campaign: {', '.join(f'{k:.6g}' for k in knots)} Hz",
        "",
        f"| walking backwards at {abs(BACKWARD_HZ):g} Hz | RMS(e) / floor | "
        "RMS(e_td) / floor |",
        "|---|---|---|",
        *(f"| {b.case} | {b.error_ratio:.2f} | {b.trend_deviation_ratio:.2f} |"
          for b in backward),
    ]
    return ExperimentResult("rate", options.seed, [csv_path], [png_path], "\n".join(lines))
