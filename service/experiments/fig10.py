"""`fig10`: the paper's Fig. 10/11 analogue, plus the campaign Fig. 12 plots from.

Twenty learning trials cycling through 1, 10, 21, 17 Hz (five trials each) with the
Fourier + slope basis, M = 100: RMS(e) and RMS(e_td) per trial (Fig. 10), and the error
versus α at trials 0, 5, 9, 10, 15 (Fig. 11).
"""

from __future__ import annotations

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
from piezo_ilc.service.experiments.methods import AlphaDomainILC
from piezo_ilc.service.experiments.runner import Campaign, figures_rows, run_campaign, write_csv

if TYPE_CHECKING:
    from matplotlib.figure import Figure
from piezo_ilc.service.experiments.simulator import PlantSimulator
from piezo_ilc.service.learning import LearningConfig

FIG11_TRIALS = (0, 5, 9, 10, 15)
# the last two trials of each block: is what learning leaves reproducible, and in what?
SETTLED_PAIRS = ((3, 4), (8, 9), (13, 14), (18, 19))
PROFILE_BINS = 256
HARMONICS = 100
FIG11_ALPHA_SPAN = 3.0 * np.pi  # the 1.5 cycles a 1.5 s trial covers at 1 Hz


def learn_campaign(
    actuator: str, seed: int, trial_count: int = TRIAL_COUNT,
    duration_s: float = TRIAL_DURATION_S, keep_trials: tuple[int, ...] = FIG11_TRIALS,
) -> tuple[PlantSimulator, Campaign]:
    """The Fig. 10 campaign: γ = 1/ĉ, M = 100 harmonics plus the slope."""
    simulator = PlantSimulator(actuator)
    design = simulator.design
    method = AlphaDomainILC(
        "alpha-Fourier+slope",
        LearningConfig(design=design, learning_gain=1.0 / design.shear_gain,
                       harmonics=HARMONICS, slope=True),
    )
    schedule = cycling_schedule(FIG10_FREQUENCIES_HZ, trial_count)
    campaign = run_campaign(method, simulator, schedule, duration_s, seed, keep_trials)
    return simulator, campaign


def _alpha_profile(alpha: np.ndarray, values: np.ndarray) -> np.ndarray:
    """Mean of ``values`` in equal bins of α mod 2π (the α-periodic part)."""
    bins = np.minimum((np.mod(alpha, 2 * np.pi) / (2 * np.pi) * PROFILE_BINS).astype(int),
                      PROFILE_BINS - 1)
    counts = np.bincount(bins, minlength=PROFILE_BINS)
    profile: np.ndarray = np.bincount(bins, values, PROFILE_BINS) / np.maximum(counts, 1)
    return profile


def residual_correlations(campaign: Campaign) -> list[tuple[int, int, float, float, float]]:
    """For each kept pair of settled trials at one f_α: (j, k, f_α, correlation of e_td in
    time from the trial start, correlation of their α-periodic profiles)."""
    found = []
    frequencies = campaign.series("f_alpha_hz")
    for first, second in SETTLED_PAIRS:
        if first not in campaign.snapshots or second not in campaign.snapshots:
            continue
        a, b = campaign.snapshots[first], campaign.snapshots[second]
        n = min(a.alpha.size, b.alpha.size)
        in_time = float(np.corrcoef(a.trend_deviation[:n], b.trend_deviation[:n])[0, 1])
        in_alpha = float(np.corrcoef(_alpha_profile(a.alpha, a.trend_deviation),
                                     _alpha_profile(b.alpha, b.trend_deviation))[0, 1])
        found.append((first, second, float(frequencies[first]), in_time, in_alpha))
    return found


def plot(campaign: Campaign, title: str) -> Figure:
    """Top: RMS(e), RMS(e_td) and the floor per trial; bottom: e and e_td versus α."""
    kept = [t for t in FIG11_TRIALS if t in campaign.snapshots]
    figure, axes = new_figure(2, max(len(kept), 1), 3.0 * max(len(kept), 1), 6.4)
    gs = axes[0][0].get_gridspec()
    for axis in axes[0]:
        axis.remove()
    top = figure.add_subplot(gs[0, :])
    trials = campaign.series("trial")
    top.semilogy(trials, campaign.series("rms_error") * 1e9, "o-", label="RMS(e)")
    top.semilogy(trials, campaign.series("rms_trend_deviation") * 1e9, "s-",
                 label="RMS(e_td)")
    top.semilogy(trials, campaign.series("noise_floor") * 1e9, "k:", label="noise floor")
    frequencies = campaign.series("f_alpha_hz")
    for trial, frequency in zip(trials, frequencies, strict=True):
        if trial == 0 or frequency != frequencies[int(trial) - 1]:
            top.axvline(trial - 0.5, color="grey", linewidth=0.6)
            top.text(trial - 0.4, top.get_ylim()[1], f"{frequency:g} Hz", fontsize=7,
                     va="top")
    top.set_xlabel("trial")
    top.set_ylabel("[nm]")
    top.set_title(title, fontsize=9)
    top.legend(fontsize=7, loc="center right")
    for axis, trial in zip(axes[1], kept, strict=False):
        snapshot = campaign.snapshots[trial]
        relative = snapshot.alpha - snapshot.alpha[0]
        window = relative <= FIG11_ALPHA_SPAN  # every trial covers 1.5 cycles
        axis.plot(relative[window], snapshot.error[window] * 1e9, linewidth=0.5,
                  label="e")
        axis.plot(relative[window], snapshot.trend_deviation[window] * 1e9, linewidth=0.5,
                  label="e_td")
        axis.set_title(f"trial {trial} ({frequencies[trial]:g} Hz)", fontsize=8)
        axis.set_xlabel("α − α₀ [rad]")
    axes[1][0].legend(fontsize=7)
    axes[1][0].set_ylabel("error [nm]")
    return figure


def run(options: ExperimentOptions) -> ExperimentResult:
    actuator = options.actuators[0] if options.actuators else "default"
    kept = tuple(sorted({*FIG11_TRIALS, *(t for pair in SETTLED_PAIRS for t in pair)}))
    simulator, campaign = learn_campaign(actuator, options.seed, keep_trials=kept)
    out = output_dir(options.out_dir)
    csv_path = write_csv(
        out / "fig10.csv", figures_rows([campaign], {"actuator": simulator.name})
    )
    title = (f"{simulator.name}: α-domain ILC, M = {HARMONICS} + slope, γ = 1/ĉ, "
             f"seed {options.seed}")
    png_path = save_figure(plot(campaign, title), out / "fig10.png")
    lines = ["| trial | f_α [Hz] | RMS(e) [nm] | RMS(e_td) [nm] | e_td / floor |",
             "|---|---|---|---|---|"]
    for figures in campaign.figures:
        lines.append(
            f"| {figures.trial} | {figures.f_alpha_hz:g} | {figures.rms_error * 1e9:.2f} | "
            f"{figures.rms_trend_deviation * 1e9:.3f} | {figures.floor_ratio:.3g} |"
        )
    lines += ["", "| settled trials | f_α [Hz] | e_td correlation in time | "
              "correlation of the α-periodic profiles |", "|---|---|---|---|"]
    for first, second, frequency, in_time, in_alpha in residual_correlations(campaign):
        lines.append(f"| {first}, {second} | {frequency:g} | {in_time:.2f} | {in_alpha:.2f} |")
    return ExperimentResult("fig10", options.seed, [csv_path], [png_path], "\n".join(lines))
