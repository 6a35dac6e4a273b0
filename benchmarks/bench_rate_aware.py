"""Benchmark of the rate-aware learner against one table (issue 11), on the simulator.

Run: ``.venv/bin/python benchmarks/bench_rate_aware.py`` (about a minute; ``--quick``
skips the plant-sensitivity part). Prints, and asserts nothing:

1. the acceptance table: after the paper's 20-trial campaign (1, 10, 21, 17 Hz) RMS(e)
   and RMS(e_td) with their floors and ratios per frequency (learned and never visited)
   and on a 1 → 21 Hz ramp, one table against rate-aware, and whether issue 11's
   criteria hold;
2. the alternative the issue reported failing: a fixed knot grid updated by interpolation
   weights;
3. short trials with and without the noise bound (the issue's 21 Hz, 238-sample update);
4. how the result depends on the plant: 400/250 Hz amplifier lags, a 50 ms rate memory;
5. the cost of one update.
"""

from __future__ import annotations

import argparse
import statistics
import sys
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from piezo_ilc.service.experiments import rate
from piezo_ilc.service.experiments.analysis import rms
from piezo_ilc.service.experiments.methods import RateAwareILC
from piezo_ilc.service.experiments.runner import NoiseFloors, evaluate, trial_seed
from piezo_ilc.service.experiments.simulator import PlantSimulator
from piezo_ilc.service.experiments.trial import Command, KnotSet, TrialData
from piezo_ilc.service.learning import (
    Learner,
    LearningConfig,
    LearningError,
    LearningState,
    RateAwareConfig,
    knot_weights,
    tracking_error,
    trend_deviation,
)

ACCEPTED_HZ = (1.0, 10.0, 21.0, 17.0, 5.0, 14.0)
CAMPAIGN = [1.0] * 5 + [10.0] * 5 + [21.0] * 5 + [17.0] * 5
FIXED_GRID_HZ = (1.0, 3.0, 9.0, 27.0)


def acceptance(seed: int) -> rate.RateStudy:
    result = rate.study("default", seed)
    print(rate.summary_table(result, rate.EVALUATION_FREQUENCIES_HZ))
    figures = dict(zip(rate.EVALUATION_FREQUENCIES_HZ, result.evaluation[rate.RATE_AWARE],
                       strict=True))
    worst_e = max(figures[f].error_floor_ratio for f in ACCEPTED_HZ)
    worst_td = max(figures[f].floor_ratio for f in ACCEPTED_HZ)
    ramp = result.ramp[rate.RATE_AWARE].error_floor_ratio
    print(f"\nrate-aware at {', '.join(f'{f:g}' for f in ACCEPTED_HZ)} Hz: worst RMS(e) "
          f"{worst_e:.2f}x floor (criterion <= 3: {'holds' if worst_e <= 3 else 'FAILS'}), "
          f"worst RMS(e_td) {worst_td:.2f}x (<= 1.2: {'holds' if worst_td <= 1.2 else 'FAILS'})"
          f"; ramp RMS(e) {ramp:.2f}x (<= 3: {'holds' if ramp <= 3 else 'FAILS'})")
    return result


class FixedGridByWeights:
    """The alternative the issue reported: knots on a fixed grid, each trial's θ_e added
    to every knot times its interpolation weight at the trial's frequency."""

    name = "fixed grid, weighted updates"

    def __init__(self, simulator: PlantSimulator) -> None:
        design = simulator.design
        self.learner = Learner(LearningConfig(design=design, learning_gain=1 / design.shear_gain))
        self.theta = np.zeros((len(FIXED_GRID_HZ), self.learner.size))

    def command(self, sample_count: int) -> Command:
        del sample_count
        tables = np.stack([
            np.asarray(self.learner.tables(self._state(theta)).volts) for theta in self.theta
        ])
        knots = KnotSet(np.array(FIXED_GRID_HZ), tables)
        return Command(tables[0], knots=(knots, knots))

    def _state(self, theta: np.ndarray) -> LearningState:
        return LearningState(0, theta, self.learner.basis, self.learner.initial_state().forgetting)

    def learn(self, trial: TrialData) -> None:
        weights = knot_weights(FIXED_GRID_HZ, [trial.f_alpha_mean])[0]
        outcome = self.learner.learn(self.learner.initial_state(), trial.alpha, trial.position)
        step = outcome.state.theta_u  # γ·θ_e from a zero state (the constant as well)
        self.theta = self.theta + weights[:, np.newaxis] * step[np.newaxis, :]


def alternatives(seed: int) -> None:
    simulator = PlantSimulator("default")
    floors = NoiseFloors(simulator)
    method = FixedGridByWeights(simulator)
    for j, f in enumerate(CAMPAIGN):
        method.learn(simulator.run(method.command(0), f, 1.5, trial_seed(seed, j)))
    print(f"\n{method.name} (knots {', '.join(f'{f:g}' for f in FIXED_GRID_HZ)} Hz), after "
          "the same campaign:")
    print("| f_α [Hz] | RMS(e) / floor | RMS(e_td) / floor |\n|---|---|---|")
    for i, f in enumerate(rate.EVALUATION_FREQUENCIES_HZ):
        figures, _ = evaluate(method.command(0), simulator, f, 1.5,
                              trial_seed(seed, rate.EVALUATION_SEED_OFFSET + i), floors)
        print(f"| {f:g} | {figures.error_floor_ratio:.2f} | {figures.floor_ratio:.2f} |")


def _decimated(data: TrialData, every: int, seed: int) -> TrialData:
    rng = np.random.default_rng(seed)
    blocks = data.sample_count // every
    keep = np.arange(blocks) * every + rng.integers(0, every, blocks)
    return TrialData(data.t[keep], data.alpha[keep], data.position[keep], data.f_alpha_mean)


def short_trials(seed: int) -> None:
    """Long 21 Hz trials, then one short 1 kHz update, with the bounds and without."""
    simulator = PlantSimulator("default")
    design = simulator.design
    print("\nshort 21 Hz updates (1 kHz dithered telemetry) after 4 long trials, "
          "next RMS(e_td) [nm]:")
    print("| update | samples | bounded (4/parameter, noise gain 0.3) | plain least squares |")
    print("|---|---|---|---|")
    for cycles in (5, 8, 17, 25, 40):
        cells = []
        samples = 0
        for bounded in (True, False):
            learning = LearningConfig(design=design, learning_gain=1 / design.shear_gain,
                                      noise_gain_limit=0.3 if bounded else 10.0,
                                      min_samples_per_parameter=4.0 if bounded else 1.0)
            method = RateAwareILC("r", RateAwareConfig(learning))
            for j in range(4):
                method.learn(simulator.run(method.command(0), 21.0, 1.5, trial_seed(seed, j)))
            data = _decimated(simulator.run(method.command(0), 21.0, cycles / 21.0,
                                            trial_seed(seed, 10 + cycles)), 10, cycles)
            samples = data.sample_count
            try:
                method.learn(data)
            except LearningError as error:
                cells.append(f"refused ({type(error).__name__})")
                continue
            after = simulator.run(method.command(0), 21.0, 1.5, trial_seed(seed, 50 + cycles))
            e = tracking_error(after.alpha, after.position, simulator.step_size)
            gain = method.outcomes[-1].fit.noise_gain
            cells.append(f"{rms(trend_deviation(after.alpha, e)) * 1e9:.2f} (noise gain "
                         f"{gain:.2f})")
        print(f"| {cycles} cycles | {samples} | {cells[0]} | {cells[1]} |")


def sensitivity(seed: int) -> None:
    base = PlantSimulator("default").params
    variants = {
        "400/250 Hz shear/clamp lags": base.replace(
            shear_time_constant_s=1 / (2 * np.pi * 400), clamp_time_constant_s=1 / (2 * np.pi * 250)
        ),
        "rate gain memory 50 ms": base.replace(creep_time_constant_s=0.05),
        "no rate effects": base.without_rate_effects(),
    }
    print("\nplant sensitivity (rate-aware after the campaign; RMS(e) / floor):")
    print("| plant | 1 Hz | 3 Hz | 5 Hz | 14 Hz | 21 Hz | ramp 1→21 | worst RMS(e_td) / floor |")
    print("|---|---|---|---|---|---|---|---|")
    for name, params in variants.items():
        result = rate.study(PlantSimulator(params), seed)
        figures = dict(zip(rate.EVALUATION_FREQUENCIES_HZ, result.evaluation[rate.RATE_AWARE],
                           strict=True))
        cells = " | ".join(
            f"{figures[f].error_floor_ratio:.2f}" for f in (1.0, 3.0, 5.0, 14.0, 21.0)
        )
        worst = max(x.floor_ratio for x in figures.values())
        print(f"| {name} | {cells} | {result.ramp[rate.RATE_AWARE].error_floor_ratio:.2f} | "
              f"{worst:.2f} |")


def timing(seed: int) -> None:
    simulator = PlantSimulator("default")
    design = simulator.design
    learning = LearningConfig(design=design, learning_gain=1 / design.shear_gain)
    print("\ncost of one RateAwareLearner.learn (median of 5, this process's CPU time):")
    print("| trial | samples | knots fitted | wall [ms] | CPU [ms] |\n|---|---|---|---|---|")
    cases = {
        "constant 10 Hz, 1.5 s": (10.0, 1.5),
        "stepped 1/10/21/17 Hz, 4 s": (lambda t: np.select(
            [t < 1, t < 2, t < 3], [1.0, 10.0, 21.0], 17.0), 4.0),
        "ramp 1 -> 21 Hz, 2 s": (rate.ramp_profile, 2.0),
        "constant 10 Hz, 10 s": (10.0, 10.0),
    }
    for name, (profile, duration) in cases.items():
        method = RateAwareILC("r", RateAwareConfig(learning))
        data = simulator.run(method.command(0), profile, duration, trial_seed(seed, 0))
        walls, cpus = [], []
        for _ in range(5):
            start, start_cpu = time.perf_counter(), time.process_time()
            outcome = method.learner.learn(method.state, data.t, data.alpha, data.position)
            walls.append(time.perf_counter() - start)
            cpus.append(time.process_time() - start_cpu)
        fitted = sum(k.updated for k in outcome.knots)
        print(f"| {name} | {data.sample_count} | {fitted} | "
              f"{statistics.median(walls) * 1e3:.0f} | {statistics.median(cpus) * 1e3:.0f} |")


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--seed", type=int, default=0, help="base seed of the trials")
    parser.add_argument("--quick", action="store_true", help="skip the plant sensitivity")
    args = parser.parse_args()
    acceptance(args.seed)
    alternatives(args.seed)
    short_trials(args.seed)
    if not args.quick:
        sensitivity(args.seed)
    timing(args.seed)
    return 0


if __name__ == "__main__":
    sys.exit(main())
