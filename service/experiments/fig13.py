"""`fig13`: learning with and without a separate hysteresis feed-forward (paper Fig. 13).

Trials cycle through 1, 5, 8, 3 Hz on an actuator with shear hysteresis. Four methods on
the same trials: nominal, feed-forward only, learning only, learning on top of the
feed-forward. The feed-forward is a deliberately simple inverse model (one play operator,
:meth:`HysteresisModel.simple_for`); learning absorbs the rate-independent part either
way, and the rate-dependent slope change at every change of f_α remains in both.
"""

from __future__ import annotations

from piezo_ilc.service.experiments.common import (
    FIG13_FREQUENCIES_HZ,
    TRIAL_COUNT,
    TRIAL_DURATION_S,
    ExperimentOptions,
    ExperimentResult,
    cycling_schedule,
    format_ratio,
    new_figure,
    output_dir,
    save_figure,
)
from piezo_ilc.service.experiments.hysteresis import HysteresisFeedForward, HysteresisModel
from piezo_ilc.service.experiments.methods import AlphaDomainILC, CompensationMethod, NoLearning
from piezo_ilc.service.experiments.runner import Campaign, figures_rows, run_side_by_side, write_csv
from piezo_ilc.service.experiments.simulator import PlantSimulator
from piezo_ilc.service.learning import LearningConfig

DEFAULT_ACTUATOR = "stiff-hysteretic"
HARMONICS = 100


def campaigns(
    actuator: str, seed: int, trial_count: int = TRIAL_COUNT,
    duration_s: float = TRIAL_DURATION_S,
) -> tuple[PlantSimulator, list[Campaign]]:
    simulator = PlantSimulator(actuator)
    design = simulator.design
    model = HysteresisModel.simple_for(simulator.params)

    def learning() -> AlphaDomainILC:
        return AlphaDomainILC(
            "learning",
            LearningConfig(design=design, learning_gain=1.0 / design.shear_gain,
                           harmonics=HARMONICS, slope=True),
        )

    methods: list[CompensationMethod] = [
        NoLearning(simulator.nominal_volts),
        HysteresisFeedForward(NoLearning(simulator.nominal_volts), model),
        learning(),
        HysteresisFeedForward(learning(), model),
    ]
    schedule = cycling_schedule(FIG13_FREQUENCIES_HZ, trial_count)
    return simulator, run_side_by_side(methods, simulator, schedule, duration_s, seed)


def run(options: ExperimentOptions) -> ExperimentResult:
    actuator = options.actuators[0] if options.actuators else DEFAULT_ACTUATOR
    simulator, results = campaigns(actuator, options.seed)
    options.report(f"fig13: {len(results)} campaigns done")
    out = output_dir(options.out_dir)
    csv_path = write_csv(out / "fig13.csv", figures_rows(results, {"actuator": simulator.name}))
    figure, axes = new_figure(1, 2, 11.0, 4.0)
    for campaign in results:
        trials = campaign.series("trial")
        axes[0][0].semilogy(trials, campaign.series("rms_error") * 1e9, ".-",
                            label=campaign.method)
        axes[0][1].semilogy(trials, campaign.floor_ratios(), ".-", label=campaign.method)
    axes[0][0].set_ylabel("RMS(e) [nm]")
    axes[0][1].set_ylabel("RMS(e_td) / noise floor")
    for axis in axes[0]:
        axis.set_xlabel("trial (1, 5, 8, 3 Hz, five trials each)")
    axes[0][0].set_title(f"{simulator.name}, hysteresis fraction "
                         f"{simulator.params.hysteresis_fraction:g}, seed {options.seed}",
                         fontsize=9)
    axes[0][1].legend(fontsize=7)
    png_path = save_figure(figure, out / "fig13.png")
    lines = ["| method | e_td/floor trial 0 | trial 1 | trial 4 | trial 19 | "
             "RMS(e) trial 19 [nm] | RMS(e) at trial 5 (f_α change) [nm] |",
             "|---|---|---|---|---|---|---|"]
    for campaign in results:
        ratios = campaign.floor_ratios()
        rms_error = campaign.series("rms_error") * 1e9
        last = min(19, len(ratios) - 1)
        lines.append(
            f"| {campaign.method} | {format_ratio(float(ratios[0]))} | "
            f"{format_ratio(float(ratios[min(1, last)]))} | "
            f"{format_ratio(float(ratios[min(4, last)]))} | "
            f"{format_ratio(float(ratios[last]))} | {rms_error[last]:.1f} | "
            f"{rms_error[min(5, last)]:.1f} |"
        )
    return ExperimentResult("fig13", options.seed, [csv_path], [png_path], "\n".join(lines))
