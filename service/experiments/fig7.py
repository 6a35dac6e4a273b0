"""`fig7`: the trendline deviation lines up in α, not in time (paper Fig. 7).

One nominal-table trial at each of 1, π, 2√6 and 8 Hz (not multiples of each other, so
a disturbance fixed in time cannot line up in α by accident), through the simulator's
``alpha_reproducibility``: e_td versus time, versus α, and a zoom with the sample points,
which are time-equidistant and therefore spaced differently in α at every frequency.
"""

from __future__ import annotations

import numpy as np

from piezo_ilc.service.experiments.analysis import (
    FIG7_FREQUENCIES_HZ,
    alpha_reproducibility,
    record_error,
    rms,
)
from piezo_ilc.service.experiments.common import (
    ExperimentOptions,
    ExperimentResult,
    new_figure,
    output_dir,
    save_figure,
)
from piezo_ilc.service.experiments.runner import trial_seed, write_csv
from piezo_ilc.service.experiments.simulator import PlantSimulator
from piezo_ilc.service.learning import trend_deviation

DURATION_S = 2.0  # two cycles at 1 Hz: the common α range of all four trials
ZOOM_RAD = (3.05, 3.2)  # around the takeover at α ≈ π, where e_td changes fastest


def run(options: ExperimentOptions) -> ExperimentResult:
    actuator = options.actuators[0] if options.actuators else "default"
    simulator = PlantSimulator(actuator)
    seed = trial_seed(options.seed, 0)
    result = alpha_reproducibility(
        simulator.params, simulator.nominal_volts, FIG7_FREQUENCIES_HZ, DURATION_S,
        seed=seed,
    )
    out = output_dir(options.out_dir)
    rows: list[dict[str, object]] = []
    count = len(result.frequencies_hz)
    for index, (frequency, record) in enumerate(
        zip(result.frequencies_hz, result.records, strict=True)
    ):
        deviation = trend_deviation(record.alpha, record_error(record))
        others = [k for k in range(count) if k != index]
        rows.append({
            "trial": index,
            "seed": seed + index,  # alpha_reproducibility seeds trial k with seed + k
            "f_alpha_hz": float(frequency),
            "sample_count": int(record.t.size),
            "rms_error": rms(record_error(record)),
            "rms_trend_deviation": float(np.sqrt(np.mean(deviation**2))),
            "min_correlation_alpha": float(np.min(result.correlation_alpha[index, others])),
            "max_abs_correlation_time": float(
                np.max(np.abs(result.correlation_time[index, others]))
            ),
        })
    csv_path = write_csv(out / "fig7.csv", rows)

    figure, axes = new_figure(1, 3, 15.0, 4.0)
    in_time, in_alpha, zoom = axes[0]
    for index, frequency in enumerate(result.frequencies_hz):
        label = f"{frequency:.3g} Hz"
        in_time.plot(result.time_grid, result.e_td_time[index] * 1e9, linewidth=0.7,
                     label=label)
        in_alpha.plot(result.alpha_grid, result.e_td_alpha[index] * 1e9, linewidth=0.7,
                      label=label)
        record = result.records[index]
        relative = record.alpha - record.alpha[0]
        common = relative <= result.alpha_grid[-1]
        samples_td = trend_deviation(relative[common], record_error(record)[common])
        window = (relative[common] >= ZOOM_RAD[0]) & (relative[common] <= ZOOM_RAD[1])
        zoom.plot(relative[common][window], samples_td[window] * 1e9, "o",
                  markersize=1.5 + 1.5 * index, fillstyle="none", linewidth=0, label=label)
    in_time.set_xlabel("t [s]")
    in_time.set_title(f"e_td in time: max |corr| {result.max_abs_correlation_time:.2f}",
                      fontsize=9)
    in_alpha.set_xlabel("α − α₀ [rad]")
    in_alpha.set_title(f"e_td in α: min corr {result.min_correlation_alpha:.3f}", fontsize=9)
    zoom.set_xlabel("α − α₀ [rad] (markers: the samples of each trial)")
    zoom.set_title("zoom: non-equidistant samples in α", fontsize=9)
    in_time.set_ylabel("e_td [nm]")
    in_time.legend(fontsize=7)
    png_path = save_figure(figure, out / "fig7.png")
    summary = (
        f"{simulator.name}, seeds {seed}…{seed + count - 1}: pairwise correlation of e_td "
        f"in α >= {result.min_correlation_alpha:.3f}, in time |corr| <= "
        f"{result.max_abs_correlation_time:.3f}"
    )
    return ExperimentResult("fig7", options.seed, [csv_path], [png_path], summary)
