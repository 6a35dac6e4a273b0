"""End-to-end learning latency: from a trial's last sample to the next tables ready.

"Ready" means what the daemon needs before it can upload: the learner's update (error,
metrics, least-squares fit, parameter update, tables with voltage limiting), the int16
DAC codes of the new tables and the serialised learning state for the ledger.
Trials come from the simulator (10 kHz, 10 Hz), N = 1e4, 1e5 and 1e6 samples.

Run: .venv/bin/python benchmarks/bench_e2e.py [--repeats R] [--harmonics M]
Prints medians and the ratios between sizes measured in this run; asserts nothing.
"""

from __future__ import annotations

import argparse
import functools
import statistics
import sys
import time
from collections.abc import Callable
from pathlib import Path
from typing import TypeVar

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))  # run from a plain checkout

from service.experiments.simulator import PlantSimulator
from service.experiments.trial import Command
from service.learning import Learner, LearningConfig

SIZES = (10_000, 100_000, 1_000_000)
STEP_FREQUENCY_HZ = 10.0
T = TypeVar("T")


def _timed(function: Callable[[], T], repeats: int) -> tuple[float, T]:
    """Median wall time of ``repeats`` calls [s], and the last result."""
    durations = []
    for _ in range(repeats):
        start = time.perf_counter()
        result = function()
        durations.append(time.perf_counter() - start)
    return statistics.median(durations), result


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--repeats", type=int, default=5)
    parser.add_argument("--harmonics", type=int, default=100)
    parser.add_argument("--actuator", default="default")
    args = parser.parse_args()

    simulator = PlantSimulator(args.actuator)
    design = simulator.design
    config = LearningConfig(design=design, learning_gain=1.0 / design.shear_gain,
                            harmonics=args.harmonics, slope=True)
    learner = Learner(config)
    state = learner.initial_state()
    print(f"basis {learner.basis}, {learner.size} parameters, table length "
          f"{config.table_length}, median of {args.repeats} runs")
    print(f"{'N':>9} {'learn [ms]':>11} {'dac [ms]':>9} {'json [ms]':>10} {'total [ms]':>11} "
          f"{'ns/sample':>10} {'simulate [s]':>13}")
    totals: dict[int, float] = {}
    for size in SIZES:
        start = time.perf_counter()
        trial = simulator.run(Command(simulator.nominal_volts), STEP_FREQUENCY_HZ,
                              size / simulator.sample_rate_hz, seed=size)
        simulate_s = time.perf_counter() - start
        alpha, position = trial.alpha, trial.position

        learn_s, outcome = _timed(
            functools.partial(learner.learn, state, alpha, position), args.repeats
        )
        tables, new_state = outcome.tables, outcome.state
        dac_s, codes = _timed(tables.to_dac_codes, args.repeats)
        json_s, _ = _timed(new_state.to_json, args.repeats)
        assert isinstance(codes, np.ndarray) and codes.dtype == np.int16
        total = learn_s + dac_s + json_s
        totals[size] = total
        print(f"{size:>9} {learn_s * 1e3:>11.2f} {dac_s * 1e3:>9.3f} {json_s * 1e3:>10.3f} "
              f"{total * 1e3:>11.2f} {total / size * 1e9:>10.1f} {simulate_s:>13.2f}")
    smallest = SIZES[0]
    for size in SIZES[1:]:
        print(f"ratio total N={size:.0e} / N={smallest:.0e}: "
              f"{totals[size] / totals[smallest]:.1f} (samples ×{size // smallest})")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
