"""Benchmark of learning on classic CAN and in both directions (issue 19), offline.

Run: ``.venv/bin/python benchmarks/bench_classic_learning.py`` (about two minutes;
``--quick``: the issue's campaign only). The simulator (``service.experiments``) plays the
default actuator at 10 kHz; classic CAN keeps one sample per block of ten at the board's
dithered offset (``sim_bus.board.dither_offsets``), as the simulated board sends it.
Trials are as long as the daemon's default campaign makes them (1 s, at least two
cycles). Prints, and asserts nothing:

1. the issue's campaign (1, 10, 21, 17 Hz, 20 trials) on classic CAN, RMS(e_td)/floor
   per trial, with the ridge shrinking the slope (before the fix) and with the slope
   profiled out (now), and on CAN FD;
2. an alternating 40-trial campaign (1, -1, 10, -10, 21, -21, 17, -17 Hz: the paper's
   campaign each way) on both buses: RMS(e)/floor and RMS(e_td)/floor at the end, at the
   visited and the unvisited 5 and 14 Hz, both directions, and the worst growth of a
   trial over the best before it at a comparable step frequency;
3. walking backward with the forward tables (mirrored) against backward knots of its own.
"""

from __future__ import annotations

import argparse
import math
import sys
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from piezo_ilc.service.experiments.analysis import rms
from piezo_ilc.service.experiments.methods import RateAwareILC
from piezo_ilc.service.experiments.simulator import PlantSimulator
from piezo_ilc.service.experiments.trial import TrialData
from piezo_ilc.service.learning import (
    LearningConfig,
    RateAwareConfig,
    RateAwareLearner,
    tracking_error,
    trend_deviation,
)
from piezo_ilc.sim_bus.board import dither_offsets
from piezo_ilc.sim_bus.plant import run_trial
from piezo_ilc.sim_bus.plant.reference import reference_tables

DECIMATION = 10  # classic CAN: one telemetry sample per ten board samples
PAPER_HZ = [1.0, 10.0, 21.0, 17.0]
ALTERNATING_HZ = [1.0, -1.0, 10.0, -10.0, 21.0, -21.0, 17.0, -17.0]
UNVISITED_HZ = [5.0, -5.0, 14.0, -14.0]
COMPARABLE = 0.2  # the divergence guard's frequency_match


class SlopeShrinkingLearner(RateAwareLearner):
    """The learner as it was before issue 19: the noise bound's ridge shrinks the slope
    with the harmonics (no column is profiled out but the offset)."""

    def _slope_columns(self, knot_count: int) -> list[int]:
        del knot_count
        return []


def trial_cycles(f_hz: float) -> int:
    """The daemon's default trial: whole cycles covering 1 s, at least two."""
    return max(2, math.ceil(abs(f_hz) - 1e-9))


def telemetry(data: TrialData, classic: bool, seed: int) -> TrialData:
    """What the bus delivers of a 10 kHz trial."""
    if not classic:
        return data
    seq = np.arange(data.t.size)
    keep = seq % DECIMATION == dither_offsets(seq // DECIMATION, seed)
    return TrialData(data.t[keep], data.alpha[keep], data.position[keep], data.f_alpha_mean)


def figures(data: TrialData, step_size: float) -> tuple[float, float]:
    """RMS(e) and RMS(e_td) [m] of a trial."""
    error = tracking_error(data.alpha, data.position, step_size)
    return rms(error), rms(trend_deviation(data.alpha, error))


class Floors:
    """RMS(e) and RMS(e_td) floors of a trial as the bus samples it: the actuator with only
    the measurement left, driven exactly, the same noise seed."""

    def __init__(self, simulator: PlantSimulator) -> None:
        self.clean = simulator.params.measurement_only()
        self.tables = reference_tables(self.clean)

    def of(self, f_hz: float, duration_s: float, seed: int, classic: bool) -> tuple[float, float]:
        record = run_trial(self.clean, self.tables, f_hz, duration_s, seed=seed)
        data = TrialData(np.asarray(record.t), np.asarray(record.alpha),
                         np.asarray(record.position_measured), f_hz)
        return figures(telemetry(data, classic, seed), record.step_size_m_per_rad)


def new_method(simulator: PlantSimulator, shrink_slope: bool = False) -> RateAwareILC:
    design = simulator.design
    config = RateAwareConfig(LearningConfig(design=design, learning_gain=1.0 / design.shear_gain))
    method = RateAwareILC("rate-aware", config)
    if shrink_slope:
        method.learner = SlopeShrinkingLearner(config)
        method.state = method.learner.initial_state()
    return method


def campaign(
    simulator: PlantSimulator, floors: Floors, method: RateAwareILC, frequencies: list[float],
    trials: int, classic: bool, seed: int,
) -> list[tuple[float, float, float]]:
    """Run and learn ``trials`` trials cycling ``frequencies``; per trial (f, RMS(e)/floor,
    RMS(e_td)/floor) of the trial before its update."""
    found = []
    for j in range(trials):
        f = frequencies[j % len(frequencies)]
        duration = trial_cycles(f) / abs(f)
        data = telemetry(simulator.run(method.command(0), f, duration, seed + j), classic,
                         seed + j)
        error, trend = figures(data, simulator.step_size)
        floor_e, floor_td = floors.of(f, duration, seed + j, classic)
        found.append((f, error / floor_e, trend / floor_td))
        method.learn(data)
    return found


def evaluate(
    simulator: PlantSimulator, floors: Floors, method: RateAwareILC, f: float, classic: bool,
    seed: int,
) -> tuple[float, float]:
    """RMS(e)/floor and RMS(e_td)/floor of one trial at ``f`` (nothing learned)."""
    duration = trial_cycles(f) / abs(f)
    data = telemetry(simulator.run(method.command(0), f, duration, seed), classic, seed)
    error, trend = figures(data, simulator.step_size)
    floor_e, floor_td = floors.of(f, duration, seed, classic)
    return error / floor_e, trend / floor_td


def worst_growth(rows: list[tuple[float, float, float]]) -> float:
    """Largest RMS(e_td) of a trial over the best before it at a comparable f."""
    worst = 0.0
    for k, (f, _e, trend) in enumerate(rows):
        before = [t for g, _, t in rows[:k] if abs(g - f) <= COMPARABLE * max(abs(f), abs(g))]
        if before:
            worst = max(worst, trend / min(before))
    return worst


def issue_campaign(seed: int) -> None:
    simulator = PlantSimulator("default")
    floors = Floors(simulator)
    runs = {
        "classic, slope shrunk (before)": campaign(
            simulator, floors, new_method(simulator, shrink_slope=True), PAPER_HZ, 20, True,
            seed),
        "classic, slope profiled (now)": campaign(
            simulator, floors, new_method(simulator), PAPER_HZ, 20, True, seed),
        "CAN FD (now)": campaign(simulator, floors, new_method(simulator), PAPER_HZ, 20, False,
                                 seed),
    }
    print("1. the issue's campaign, RMS(e_td)/floor per trial (RMS(e)/floor in brackets)")
    names = list(runs)
    print("| trial | f [Hz] | " + " | ".join(names) + " |")
    print("|---" * (2 + len(names)) + "|")
    for j in range(20):
        cells = [f"{runs[n][j][2]:.2f} ({runs[n][j][1]:.1f})" for n in names]
        print(f"| {j} | {runs[names[0]][j][0]:g} | " + " | ".join(cells) + " |")
    print("| worst growth | | " + " | ".join(f"{worst_growth(runs[n]):.2f}" for n in names)
          + " |")


def alternating(seed: int) -> None:
    simulator = PlantSimulator("default")
    floors = Floors(simulator)
    print("\n2. alternating campaign, 40 trials (20 each way), then one trial per frequency")
    print("| bus | f [Hz] | visited | RMS(e)/floor | RMS(e_td)/floor |")
    print("|---|---|---|---|---|")
    for classic in (True, False):
        bus = "classic" if classic else "FD"
        method = new_method(simulator)
        rows = campaign(simulator, floors, method, ALTERNATING_HZ, 40, classic, seed)
        worst_e = worst_td = 0.0
        for i, f in enumerate(ALTERNATING_HZ + UNVISITED_HZ):
            error, trend = evaluate(simulator, floors, method, f, classic, seed + 500 + i)
            worst_e, worst_td = max(worst_e, error), max(worst_td, trend)
            visited = "yes" if f in ALTERNATING_HZ else "no"
            print(f"| {bus} | {f:g} | {visited} | {error:.2f} | {trend:.3f} |")
        knots = ", ".join(f"{k.frequency_hz:g}" for k in method.state.knots)
        print(f"| {bus} | worst | | {worst_e:.2f} (<= 3) | {worst_td:.3f} (<= 1.2) |")
        print(f"| {bus} | growth over best at comparable f: {worst_growth(rows):.2f} "
              f"(<= 1.5); knots {knots} Hz | | | |")


def backward(seed: int) -> None:
    simulator = PlantSimulator("default")
    floors = Floors(simulator)
    print("\n3. walking backward after the forward campaign, classic CAN")
    print("| case | f [Hz] | RMS(e)/floor | RMS(e_td)/floor |")
    print("|---|---|---|---|")
    method = new_method(simulator)
    campaign(simulator, floors, method, PAPER_HZ, 20, True, seed)
    for f in (-1.0, -10.0, -21.0):
        error, trend = evaluate(simulator, floors, method, f, True, seed + 700)
        print(f"| forward knots mirrored | {f:g} | {error:.2f} | {trend:.2f} |")
    campaign(simulator, floors, method, [-1.0, -10.0, -21.0, -17.0], 20, True, seed + 100)
    for f in (-1.0, -10.0, -21.0):
        error, trend = evaluate(simulator, floors, method, f, True, seed + 700)
        print(f"| backward knots of its own (20 trials) | {f:g} | {error:.2f} | {trend:.2f} |")
    for f in (1.0, 10.0, 21.0):
        error, trend = evaluate(simulator, floors, method, f, True, seed + 700)
        print(f"| forward, after the backward campaign | {f:g} | {error:.2f} | {trend:.2f} |")


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--quick", action="store_true", help="the issue's campaign only")
    parser.add_argument("--seed", type=int, default=3000)
    args = parser.parse_args()
    issue_campaign(args.seed)
    if not args.quick:
        alternating(args.seed)
        backward(args.seed)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
