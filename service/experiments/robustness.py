"""`robustness`: gain errors of ĉ with the divergence guard, harmonics M, sparse samples.

1. Gain error. γ = 1/ĉ while the real gain is c = ĉ/(1 + ε) for ε = −60 … +100 %
   (equivalently ĉ is off the true c by ε), so γ·c = 2.5, 1.67, 1.25, 0.83, 0.5. The
   configured bound (0 < γĉ < 2) only knows ĉ and accepts all of them; the daemon's
   ``DivergenceGuard`` sees the trials and must trip on γ·c = 2.5 only. The real gain is
   scaled in the plant (the nominal waveforms are then off by the same factor, as they
   are with a wrong ĉ) and κ is halved for this study, so c = ĉ/2 still has the voltage
   headroom to double the shear stroke.
2. Harmonics: M = 10, 50, 100, 200 on the Fig. 10 schedule.
3. Sparse samples: at 10 Hz, trials of 0.12 … 1.5 s (1.2 … 15 samples per 1024 bins),
   and 0.15 s trials with f_α ramping 5 → 21 Hz (non-equidistant in α), binned table
   against the α-domain fit.
4. Time-domain ILC on the raw error against the detrended error, with and without the
   shears' hysteresis (why the comparison's time-ILC learns the detrended error).
"""

from __future__ import annotations

from dataclasses import dataclass

from piezo_ilc.service.axis.divergence import DivergenceGuard
from piezo_ilc.service.experiments.common import (
    CONSTANT_FREQUENCY_HZ,
    FIG10_FREQUENCIES_HZ,
    TRIAL_COUNT,
    TRIAL_DURATION_S,
    ExperimentOptions,
    ExperimentResult,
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
    TimeDomainILC,
)
from piezo_ilc.service.experiments.runner import Campaign, figures_rows, run_campaign, write_csv
from piezo_ilc.service.experiments.simulator import PlantSimulator
from piezo_ilc.service.experiments.trial import FAlpha, FloatArray
from piezo_ilc.service.learning import LearningConfig, WaveformDesign

GAIN_ERRORS = (-0.6, -0.4, -0.2, 0.2, 1.0)  # ε: ĉ = c·(1 + ε)
HARMONIC_COUNTS = (10, 50, 100, 200)
SPARSE_DURATIONS_S = (0.12, 0.25, 0.5, 1.5)
RAMP_DURATION_S = 0.15  # 5 → 21 Hz: 1.95 cycles, N = 1500
ROBUSTNESS_STEP_SIZE = 1.5e-7  # κ/2: headroom for the doubled stroke c = ĉ/2 needs
# The daemon's defaults (service.config): worse by 50 % for 2 trials at a matching f_α.
GUARD_GROWTH_TOLERANCE = 0.5
GUARD_WINDOW = 2
GUARD_FREQUENCY_MATCH = 0.2


@dataclass(frozen=True)
class GainRun:
    gain_error: float
    gamma_c: float
    campaign: Campaign
    guard_trip_trial: int | None  # trial whose figures tripped the guard
    guard_reason: str


def _fourier(
    design: WaveformDesign, harmonics: int = 100, gain_ratio: float = 1.0
) -> AlphaDomainILC:
    return AlphaDomainILC(
        f"M={harmonics}",
        LearningConfig(design=design, learning_gain=gain_ratio / design.shear_gain,
                       harmonics=harmonics, slope=True),
    )


def gain_study(actuator: str, seed: int, trial_count: int = TRIAL_COUNT,
               duration_s: float = TRIAL_DURATION_S) -> list[GainRun]:
    """One campaign per ε at constant 10 Hz, each trial fed to a fresh DivergenceGuard."""
    base = PlantSimulator(actuator).params.replace(step_size_m_per_rad=ROBUSTNESS_STEP_SIZE)
    runs: list[GainRun] = []
    for gain_error in GAIN_ERRORS:
        scale = 1.0 / (1.0 + gain_error)  # true c = ĉ / (1 + ε)
        params = base.replace(
            shear_gain_group1_m_per_v=base.shear_gain_group1_m_per_v * scale,
            shear_gain_group2_m_per_v=base.shear_gain_group2_m_per_v * scale,
        )
        simulator = PlantSimulator(params)
        method = _fourier(simulator.design)
        campaign = run_campaign(method, simulator, constant_schedule(trial_count=trial_count),
                                duration_s, seed, label=f"gamma_c={scale:.2f}")
        guard = DivergenceGuard(
            GUARD_GROWTH_TOLERANCE, GUARD_WINDOW, GUARD_FREQUENCY_MATCH
        )
        trip, reason = None, ""
        for figures in campaign.figures:
            tripped = guard.observe(figures.trial, figures.f_alpha_hz,
                                    figures.rms_trend_deviation)
            if tripped is not None:
                trip, reason = figures.trial, tripped.reason
                break
        runs.append(GainRun(gain_error, scale, campaign, trip, reason))
    return runs


def harmonics_study(actuator: str, seed: int, trial_count: int = TRIAL_COUNT,
                    duration_s: float = TRIAL_DURATION_S) -> list[Campaign]:
    simulator = PlantSimulator(actuator)
    schedule = cycling_schedule(FIG10_FREQUENCIES_HZ, trial_count)
    return [
        run_campaign(_fourier(simulator.design, m), simulator, schedule, duration_s, seed)
        for m in HARMONIC_COUNTS
    ]


def ramp_profile(t: FloatArray) -> FloatArray:
    """f_α rising linearly from 5 to 21 Hz over a trial of ``RAMP_DURATION_S``."""
    frequency: FloatArray = 5.0 + (16.0 / RAMP_DURATION_S) * t
    return frequency


def sparse_study(actuator: str, seed: int, trial_count: int = 6) -> list[tuple[float, Campaign]]:
    """Binned table and Fourier + slope at 10 Hz for shorter and shorter trials, and in
    short trials whose f_α ramps from 5 to 21 Hz (samples 4× denser in α at the start)."""
    simulator = PlantSimulator(actuator)
    design = simulator.design
    results: list[tuple[float, Campaign]] = []
    cases: list[tuple[str, float, FAlpha]] = [
        (f"10 Hz N={round(d * simulator.sample_rate_hz)}", d, CONSTANT_FREQUENCY_HZ)
        for d in SPARSE_DURATIONS_S
    ]
    cases.append((f"ramp 5-21 Hz N={round(RAMP_DURATION_S * simulator.sample_rate_hz)}",
                  RAMP_DURATION_S, ramp_profile))
    for case, duration, f_alpha in cases:
        methods: list[CompensationMethod] = [
            BinnedCorrection(simulator.nominal_volts, 1.0 / design.shear_gain,
                             design.step_size, bin_count=1024),
            _fourier(design),
        ]
        for method in methods:
            campaign = run_campaign(method, simulator, [f_alpha] * trial_count, duration, seed,
                                    label=f"{method.name} {case}")
            results.append((duration, campaign))
    return results


def time_ilc_study(actuator: str, seed: int, trial_count: int = 6,
                   duration_s: float = TRIAL_DURATION_S) -> list[Campaign]:
    """Time-domain ILC at 10 Hz: raw or detrended error, hysteresis on or off."""
    base = PlantSimulator(actuator).params
    results: list[Campaign] = []
    for hysteresis in (True, False):
        params = base if hysteresis else base.replace(hysteresis_model="none")
        simulator = PlantSimulator(params)
        design = simulator.design
        for detrend in (False, True):
            method = TimeDomainILC(simulator.nominal_volts, 1.0 / design.shear_gain,
                                   design.step_size, design.voltage_max, detrend=detrend)
            label = (f"time-ILC {'detrended' if detrend else 'raw'}, hysteresis "
                     f"{'on' if hysteresis else 'off'}")
            results.append(run_campaign(method, simulator, constant_schedule(
                CONSTANT_FREQUENCY_HZ, trial_count), duration_s, seed, label=label))
    return results


def run(options: ExperimentOptions) -> ExperimentResult:
    actuator = options.actuators[0] if options.actuators else "default"
    out = output_dir(options.out_dir)
    gains = gain_study(actuator, options.seed)
    options.report("robustness: gain study done (1/4)")
    harmonics = harmonics_study(actuator, options.seed)
    options.report("robustness: harmonics study done (2/4)")
    sparse = sparse_study(actuator, options.seed)
    options.report("robustness: sparse-sample study done (3/4)")
    time_ilc = time_ilc_study(actuator, options.seed)
    options.report("robustness: time-ILC study done (4/4)")
    rows = figures_rows([g.campaign for g in gains], {"study": "gain", "actuator": actuator})
    rows += figures_rows(harmonics, {"study": "harmonics", "actuator": actuator})
    rows += figures_rows([c for _, c in sparse], {"study": "sparse", "actuator": actuator})
    rows += figures_rows(time_ilc, {"study": "time-ILC", "actuator": actuator})
    csv_path = write_csv(out / "robustness.csv", rows)

    figure, axes = new_figure(1, 3, 15.0, 4.2)
    for g in gains:
        label = f"ε = {g.gain_error:+.0%}, γc = {g.gamma_c:.2f}"
        line = axes[0][0].semilogy(g.campaign.series("trial"), g.campaign.floor_ratios(), ".-",
                                   label=label)
        if g.guard_trip_trial is not None:
            axes[0][0].plot([g.guard_trip_trial], [g.campaign.floor_ratios()[g.guard_trip_trial]],
                            "x", markersize=12, color=line[0].get_color())
    axes[0][0].set_title("gain error of ĉ (× = divergence guard trips)", fontsize=9)
    for campaign in harmonics:
        axes[0][1].semilogy(campaign.series("trial"), campaign.floor_ratios(), ".-",
                            label=campaign.method)
    axes[0][1].set_title("harmonics M, 1/10/21/17 Hz", fontsize=9)
    for _, campaign in sparse:
        axes[0][2].semilogy(campaign.series("trial"), campaign.floor_ratios(), ".-",
                            label=campaign.method)
    axes[0][2].set_title("samples per trial (1024 bins)", fontsize=9)
    for axis in axes[0]:
        axis.set_xlabel("trial")
        axis.legend(fontsize=6)
    axes[0][0].set_ylabel("RMS(e_td) / noise floor")
    png_path = save_figure(figure, out / "robustness.png")

    return ExperimentResult("robustness", options.seed, [csv_path], [png_path],
                            summary(gains, harmonics, sparse, time_ilc))


def _ratios(campaign: Campaign, trials: tuple[int, ...]) -> str:
    ratios = campaign.floor_ratios()
    return " | ".join(format_ratio(float(ratios[k])) for k in trials)


def summary(gains: list[GainRun], harmonics: list[Campaign],
            sparse: list[tuple[float, Campaign]], time_ilc: list[Campaign]) -> str:
    """Markdown tables of the three studies."""
    lines = ["| ĉ error ε | true γ·c | e_td/floor after 1 | 3 | 10 | divergence guard |",
             "|---|---|---|---|---|---|"]
    for g in gains:
        trip = "no trip" if g.guard_trip_trial is None else f"trips at trial {g.guard_trip_trial}"
        lines.append(f"| {g.gain_error:+.0%} | {g.gamma_c:.2f} | "
                     f"{_ratios(g.campaign, (1, 3, 10))} | {trip} |")
    lines += ["", "| M | e_td/floor after 1 | 3 | 10 | 20 | mean over 1…20 |",
              "|---|---|---|---|---|---|"]
    for campaign in harmonics:
        mean = format_ratio(float(campaign.floor_ratios()[1:].mean()))
        lines.append(f"| {campaign.method} | {_ratios(campaign, (1, 3, 10, 20))} | {mean} |")
    lines += ["", "| method, samples per trial | e_td/floor after 1 | after 5 |", "|---|---|---|"]
    for _, campaign in sparse:
        lines.append(f"| {campaign.method} | {_ratios(campaign, (1, len(campaign.figures) - 1))} |")
    lines += ["", "| time-domain ILC at 10 Hz | RMS(e_td) [nm] in trials 0…5 |", "|---|---|"]
    for campaign in time_ilc:
        values = ", ".join(f"{v * 1e9:.3g}" for v in campaign.series("rms_trend_deviation"))
        lines.append(f"| {campaign.method} | {values} |")
    return "\n".join(lines)
