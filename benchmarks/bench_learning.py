"""Benchmark: streaming normal equations with the Fourier fast path vs the naive formula.

    .venv/bin/python benchmarks/bench_learning.py            # N = 1e4, 1e5, 1e6
    .venv/bin/python benchmarks/bench_learning.py --quick    # N = 1e4, 1e5

Basis: Fourier M = 100 + slope + constant (m = 202). Trials are time-equidistant at
10 kHz with f_α stepping through 1, 10, 21, 17 Hz, so the samples are not equidistant in α.
Naive: Φ (N × m) built explicitly and solved with numpy.linalg.lstsq. Both are timed in the
same run (best of a few repeats) and must agree on θ to 1e-8 relative, else exit 1.
"""

from __future__ import annotations

import argparse
import functools
import sys
import time
from collections.abc import Callable
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from piezo_ilc.service.learning import (
    ConstantBasis,
    FourierBasis,
    Learner,
    LearningConfig,
    NormalEquations,
    SlopeBasis,
    dense_least_squares,
)
from piezo_ilc.service.learning.basis import BasisFamily

RATE_HZ = 10_000.0
TOLERANCE = 1e-8


def trial(n: int, seed: int = 0) -> tuple[np.ndarray, np.ndarray]:
    """(α, e) of a synthetic trial with n samples."""
    rng = np.random.default_rng(seed)
    f_alpha = np.repeat([1.0, 10.0, 21.0, 17.0], -(-n // 4))[:n]
    alpha = 0.37 + 2 * np.pi * np.cumsum(f_alpha) / RATE_HZ
    i = np.arange(1, 101)
    amplitudes = rng.standard_normal((2, 100)) * 1e-8 / i
    error = np.zeros(n)
    for start in range(0, n, 1 << 15):  # chunked: no N × 100 temporary
        a = alpha[start : start + (1 << 15)]
        angles = np.multiply.outer(a, i)
        error[start : start + a.shape[0]] = (
            np.cos(angles) @ amplitudes[0] + np.sin(angles) @ amplitudes[1]
        )
    error += 2e-10 * (alpha - alpha[0]) + 1e-9 * rng.standard_normal(n)
    return alpha, error


def best_time(function: Callable[[], np.ndarray], repeats: int) -> tuple[float, float, np.ndarray]:
    """Shortest wall time and shortest process CPU time of ``repeats`` calls, last result.

    CPU time (all threads of this process) is printed too because the wall time of a
    shared machine depends on what else runs; CPU time measures the work done.
    """
    wall, cpu, result = float("inf"), float("inf"), np.zeros(0)
    for _ in range(repeats):
        start, start_cpu = time.perf_counter(), time.process_time()
        result = function()
        wall = min(wall, time.perf_counter() - start)
        cpu = min(cpu, time.process_time() - start_cpu)
    return wall, cpu, result


def streaming(families: list[BasisFamily], alpha: np.ndarray, error: np.ndarray) -> np.ndarray:
    equations = NormalEquations(families, origin=float(alpha[0]))
    equations.add(alpha, error)
    return equations.solve().theta


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--quick", action="store_true", help="N = 1e4 and 1e5 only")
    args = parser.parse_args()
    sizes = [10_000, 100_000] if args.quick else [10_000, 100_000, 1_000_000]
    families: list[BasisFamily] = [FourierBasis(100), SlopeBasis(), ConstantBasis()]
    m = sum(f.size for f in families)
    print(f"basis: Fourier M=100 + slope + constant (m = {m}); f_alpha 1/10/21/17 Hz at 10 kHz")
    print(
        f"{'N':>9} {'naive wall [s]':>15} {'stream wall [s]':>16} {'ratio':>8}"
        f" {'naive cpu [s]':>14} {'stream cpu [s]':>15} {'cpu ratio':>10} {'rel. diff θ':>12}"
    )
    failed = False
    for n in sizes:
        alpha, error = trial(n)
        naive_repeats = 1 if n >= 1_000_000 else 3
        naive = functools.partial(dense_least_squares, families, alpha, error, float(alpha[0]))
        t_naive, c_naive, theta_naive = best_time(naive, naive_repeats)
        fast = functools.partial(streaming, families, alpha, error)
        t_fast, c_fast, theta_fast = best_time(fast, 5)
        diff = float(np.linalg.norm(theta_fast - theta_naive) / np.linalg.norm(theta_naive))
        failed |= not diff <= TOLERANCE
        print(
            f"{n:>9} {t_naive:>15.4f} {t_fast:>16.4f} {t_naive / t_fast:>7.1f}x"
            f" {c_naive:>14.4f} {c_fast:>15.4f} {c_naive / c_fast:>9.1f}x {diff:>12.2e}"
        )
    # the daemon's call: a whole Learner.learn (metrics, fit, update, tables) at N = 1e5
    learner = Learner(LearningConfig())
    alpha, error = trial(100_000, seed=1)
    position = 3e-7 * alpha - error
    state = learner.initial_state()
    t_learn, _, _ = best_time(lambda: learner.learn(state, alpha, position).state.theta_u, 5)
    print(f"Learner.learn, N = 100000, M = 100, L = 1024: {t_learn:.4f} s")
    if failed:
        print(f"FAILED: θ differs by more than {TOLERANCE:g} relative", file=sys.stderr)
        return 1
    return 0


if __name__ == "__main__":
    sys.exit(main())
