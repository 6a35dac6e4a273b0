"""End-to-end learning latency: from a trial's last sample to the next tables ready.

"Ready" means what the daemon needs before it can upload: the learner's update (error,
metrics, least-squares fit, parameter update, tables with voltage limiting), the int16
DAC codes of the new tables and the serialised learning state for the ledger.
Trials come from the simulator (10 kHz, 10 Hz), N = 1e4, 1e5 and 1e6 samples.

The whole measurement runs twice, in child processes: with OpenBLAS's default thread
count and with one BLAS thread (set before numpy loads). On a loaded machine the default
threads can spin against the other processes, and the difference is large.

Run: .venv/bin/python benchmarks/bench_e2e.py [--repeats R] [--harmonics M]
Prints medians and the ratios measured in this run; asserts nothing.
"""

from __future__ import annotations

import argparse
import os
import subprocess
import sys
from pathlib import Path

BLAS_VARIABLES = ("OPENBLAS_NUM_THREADS", "OMP_NUM_THREADS", "MKL_NUM_THREADS")
SIZES = (10_000, 100_000, 1_000_000)
STEP_FREQUENCY_HZ = 10.0


def measure(repeats: int, harmonics: int, actuator: str) -> dict[int, float]:
    """Print one table; return the median total [s] per N."""
    import functools
    import statistics
    import time
    from collections.abc import Callable
    from typing import TypeVar

    import numpy as np

    sys.path.insert(0, str(Path(__file__).resolve().parents[1]))  # a plain checkout
    from piezo_ilc.service.experiments.simulator import PlantSimulator
    from piezo_ilc.service.experiments.trial import Command
    from piezo_ilc.service.learning import Learner, LearningConfig

    T = TypeVar("T")

    def timed(function: Callable[[], T]) -> tuple[float, T]:
        durations = []
        for _ in range(repeats):
            start = time.perf_counter()
            result = function()
            durations.append(time.perf_counter() - start)
        return statistics.median(durations), result

    simulator = PlantSimulator(actuator)
    design = simulator.design
    config = LearningConfig(design=design, learning_gain=1.0 / design.shear_gain,
                            harmonics=harmonics, slope=True)
    learner = Learner(config)
    state = learner.initial_state()
    threads = os.environ.get("OPENBLAS_NUM_THREADS", "default")
    print(f"BLAS threads {threads}: basis {learner.basis}, {learner.size} parameters, "
          f"table length {config.table_length}, median of {repeats} runs")
    print(f"{'N':>9} {'learn [ms]':>11} {'dac [ms]':>9} {'json [ms]':>10} {'total [ms]':>11} "
          f"{'ns/sample':>10}")
    totals: dict[int, float] = {}
    for size in SIZES:
        trial = simulator.run(Command(simulator.nominal_volts), STEP_FREQUENCY_HZ,
                              size / simulator.sample_rate_hz, seed=size)
        learn_s, outcome = timed(
            functools.partial(learner.learn, state, trial.alpha, trial.position)
        )
        dac_s, codes = timed(outcome.tables.to_dac_codes)
        json_s, _ = timed(outcome.state.to_json)
        assert isinstance(codes, np.ndarray) and codes.dtype == np.int16
        totals[size] = learn_s + dac_s + json_s
        print(f"{size:>9} {learn_s * 1e3:>11.2f} {dac_s * 1e3:>9.3f} {json_s * 1e3:>10.3f} "
              f"{totals[size] * 1e3:>11.2f} {totals[size] / size * 1e9:>10.1f}")
    for size in SIZES[1:]:
        print(f"ratio total N={size:.0e} / N={SIZES[0]:.0e}: "
              f"{totals[size] / totals[SIZES[0]]:.1f} (samples ×{size // SIZES[0]})")
    return totals


def main() -> int:
    parser = argparse.ArgumentParser(description="trial end → tables ready, N = 1e4…1e6")
    parser.add_argument("--repeats", type=int, default=5)
    parser.add_argument("--harmonics", type=int, default=100)
    parser.add_argument("--actuator", default="default")
    parser.add_argument("--child", action="store_true", help=argparse.SUPPRESS)
    args = parser.parse_args()
    if args.child:
        totals = measure(args.repeats, args.harmonics, args.actuator)
        print("TOTALS " + " ".join(f"{n}:{t!r}" for n, t in totals.items()))
        return 0
    results: dict[str, dict[int, float]] = {}
    for label, threads in (("default", None), ("1", "1")):
        environment = {k: v for k, v in os.environ.items() if k not in BLAS_VARIABLES}
        if threads is not None:
            environment.update(dict.fromkeys(BLAS_VARIABLES, threads))
        command = [sys.executable, __file__, "--child", "--repeats", str(args.repeats),
                   "--harmonics", str(args.harmonics), "--actuator", args.actuator]
        completed = subprocess.run(command, env=environment, capture_output=True, text=True,
                                   check=True)
        lines = completed.stdout.splitlines()
        print("\n".join(line for line in lines if not line.startswith("TOTALS")) + "\n")
        totals_line = next(line for line in lines if line.startswith("TOTALS"))
        results[label] = {int(k): float(v) for k, v in
                          (item.split(":") for item in totals_line.split()[1:])}
    for size in SIZES:
        print(f"N={size:.0e}: default BLAS threads / one thread = "
              f"{results['default'][size] / results['1'][size]:.1f}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
