"""Draw the paper's Fig. 7 for the simulator: e_td at 1, π, 2√6, 8 Hz in time and in α.

Thin wrapper: the numbers come from ``service.experiments.analysis.alpha_reproducibility``
with the project's nominal tables. Run:
``.venv/bin/python scripts/plot_alpha_reproducibility.py --out fig7.png``
"""

from __future__ import annotations

import argparse
import math
import sys


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description="e_td in time and in α (paper Fig. 7)")
    parser.add_argument("--actuator", default="default", help="shipped name or TOML path")
    parser.add_argument("--duration", type=float, default=2.0, help="seconds per trial")
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--out", default="alpha_reproducibility.png", help="PNG file")
    args = parser.parse_args(argv)

    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    from piezo_ilc.service.experiments.analysis import alpha_reproducibility
    from piezo_ilc.service.experiments.errors import TrialDataError
    from piezo_ilc.service.learning import WaveformDesign, nominal_tables
    from piezo_ilc.sim_bus.plant import PlantError, load_actuator

    try:
        params = load_actuator(args.actuator)
        result = alpha_reproducibility(
            params, nominal_tables(WaveformDesign(), 1024).volts, duration_s=args.duration,
            seed=args.seed,
        )
    except (PlantError, TrialDataError) as exc:
        print(f"error: {exc}", file=sys.stderr)
        return 2
    labels = ["1", "π", "2√6", "8"] if len(result.frequencies_hz) == 4 else None
    figure, (in_time, in_alpha) = plt.subplots(2, 1, figsize=(8, 6.5), constrained_layout=True)
    for row, f_alpha in enumerate(result.frequencies_hz):
        label = f"{labels[row] if labels else f'{f_alpha:.3g}'} Hz"
        in_time.plot(result.time_grid, result.e_td_time[row] * 1e9, lw=1, label=label)
        in_alpha.plot(result.alpha_grid / (2 * math.pi), result.e_td_alpha[row] * 1e9, lw=1)
    in_time.set(xlabel="t [s]", ylabel="e_td [nm]",
                title=f"in time: max |pairwise corr| {result.max_abs_correlation_time:.2f}")
    in_alpha.set(xlabel="α / 2π [cycles]", ylabel="e_td [nm]",
                 title=f"in α: min pairwise corr {result.min_correlation_alpha:.3f}")
    in_time.legend(title="f_α", ncol=4, fontsize="small")
    figure.suptitle(f"Trendline deviation, actuator '{params.name}', nominal waveforms")
    figure.savefig(args.out, dpi=120)
    print(f"wrote {args.out}: min corr in α {result.min_correlation_alpha:.3f}, "
          f"max |corr| in time {result.max_abs_correlation_time:.3f}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
