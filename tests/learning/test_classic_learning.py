"""Learning from classic-CAN telemetry (1 kHz, dithered; issue 19): the noise bound's ridge
must not shrink the slope, or the slope mismatch leaks into the applied harmonics."""

from __future__ import annotations

import math

import numpy as np

from piezo_ilc.service.learning import (
    ConstantBasis,
    FourierBasis,
    NormalEquations,
    SlopeBasis,
)
from piezo_ilc.service.learning.solve import NoiseBlock, solve_bounded
from tests.learning.rate_plant import RatePlant
from tests.learning.test_rate_aware import figures, learner_for

SIGMA = 1e-9
HARMONICS = 100


def _classic_samples(f_hz: float, cycles: int, seed: int) -> tuple[np.ndarray, np.ndarray]:
    """Times and angles of ``cycles`` at ``f_hz`` seen at 1 kHz, one board sample (10 kHz)
    per block of ten at a random offset, as classic CAN sends them."""
    rng = np.random.default_rng(seed)
    blocks = round(cycles / f_hz * 1000)
    t = (np.arange(blocks) * 10 + rng.integers(0, 10, blocks)) / 10_000.0
    return t, 0.3 + 2 * np.pi * f_hz * t


def _harmonic_rms(theta: np.ndarray) -> float:
    """RMS over one cycle of the Fourier part of θ (cos 1…M, then sin 1…M) [m]."""
    grid = np.linspace(0.0, 2 * np.pi, 4096, endpoint=False)
    orders = np.arange(1, HARMONICS + 1)
    values = (np.cos(np.outer(grid, orders)) @ theta[:HARMONICS]
              + np.sin(np.outer(grid, orders)) @ theta[HARMONICS:2 * HARMONICS])
    return float(np.sqrt(np.mean(values**2)))


def test_the_ridge_never_moves_the_slope_mismatch_into_the_harmonics() -> None:
    """10 Hz, 10 cycles, 1000 samples for 202 parameters: the noise bound needs a ridge.
    The error is a 2 % slope mismatch (≈ 190 nm over the trial) plus noise: with the slope
    profiled out the applied harmonics hold noise only (≤ the bound, 0.3σ); shrunk like the
    harmonics (before issue 19) they took a share of the slope tens of σ large."""
    _t, alpha = _classic_samples(10.0, 10, seed=1)
    rng = np.random.default_rng(2)
    slope = 0.02 * 3e-7  # [m/rad]
    error = slope * (alpha - alpha[0]) + rng.normal(0.0, SIGMA, alpha.shape)
    error -= error.mean()
    equations = NormalEquations(
        [FourierBasis(HARMONICS), SlopeBasis(), ConstantBasis()], origin=float(alpha[0])
    )
    equations.add(alpha, error)
    gram, rhs = equations.system()
    size = 2 * HARMONICS + 1
    block = NoiseBlock(np.arange(size), np.eye(size) / 2.0)  # any positive moments
    solved = {}
    for name, unshrunk in (("profiled", [size - 1]), ("shrunk", [])):
        solved[name] = solve_bounded(gram, rhs, [block], 1.0, 0.3, refuse_ill_conditioned=False,
                                     nuisance=[size], unshrunk=unshrunk)
        assert solved[name].ridge > 0.0  # the bound acts in both
    profiled, shrunk = solved["profiled"].theta, solved["shrunk"].theta
    print(f"\nharmonics from a pure slope mismatch: {_harmonic_rms(profiled) / SIGMA:.2f} sigma "
          f"with the slope profiled out, {_harmonic_rms(shrunk) / SIGMA:.2f} sigma shrunk; "
          f"slope {profiled[size - 1] / slope:.4f} / {shrunk[size - 1] / slope:.4f} of the "
          "true one")
    assert _harmonic_rms(profiled) < 0.5 * SIGMA
    assert math.isclose(profiled[size - 1], slope, rel_tol=1e-3)
    assert _harmonic_rms(shrunk) > 5.0 * SIGMA  # the failure this guards against
    assert max(solved["profiled"].noise_gains) <= 0.3 + 1e-9


def test_plain_least_squares_is_unchanged_by_profiling() -> None:
    """Without a ridge, profiling the slope out is the same least squares (FD's case)."""
    _t, alpha = _classic_samples(10.0, 40, seed=3)
    rng = np.random.default_rng(4)
    error = 1e-8 * np.sin(3 * alpha) + 1e-9 * (alpha - alpha[0]) + rng.normal(0, SIGMA,
                                                                            alpha.shape)
    equations = NormalEquations([FourierBasis(20), SlopeBasis(), ConstantBasis()],
                                origin=float(alpha[0]))
    equations.add(alpha, error)
    gram, rhs = equations.system()
    block = NoiseBlock(np.arange(41), np.eye(41))
    profiled = solve_bounded(gram, rhs, [block], 1.0, 10.0, refuse_ill_conditioned=True,
                             nuisance=[41], unshrunk=[40])
    plain = solve_bounded(gram, rhs, [block], 1.0, 10.0, refuse_ill_conditioned=True,
                          nuisance=[41])
    assert profiled.ridge == 0.0 and plain.ridge == 0.0
    np.testing.assert_allclose(profiled.theta, np.linalg.solve(gram, rhs), rtol=1e-8,
                               atol=1e-16)
    np.testing.assert_allclose(profiled.theta, plain.theta, rtol=1e-8, atol=1e-16)
    # the noise gain counts the slope's noise exactly: the same as without profiling
    np.testing.assert_allclose(profiled.noise_gains, plain.noise_gains, rtol=1e-8)


def test_a_classic_can_campaign_converges_at_every_knot() -> None:
    """The paper's campaign (1, 10, 21, 17 Hz, 20 trials) at the daemon's trial lengths
    (1 s, at least two cycles) from 1 kHz dithered telemetry: every visit stays within 1.5×
    the best at its frequency and the last ones are at the noise."""
    plant, learner = RatePlant(), learner_for(gain_ratio=1.0)
    state = learner.initial_state()
    best: dict[float, float] = {}
    lines = []
    for trial in range(20):
        f = (1.0, 10.0, 21.0, 17.0)[trial % 4]
        cycles = max(2, math.ceil(f))
        t, alpha, y = plant.trial(learner, state, f, cycles / f, 100 + trial, decimation=10)
        outcome = learner.learn(state, t, alpha, y)
        deviation = outcome.metrics.rms_trend_deviation
        gain = max(k.noise_gain for k in outcome.knots if k.updated)
        lines.append(f"{trial:3d} {f:5.1f} Hz  RMS(e_td) {deviation / SIGMA:7.3f} sigma  "
                     f"noise gain {gain:.2f}")
        if f in best:
            assert deviation <= 1.5 * best[f], "\n".join(lines)
        best[f] = min(best.get(f, math.inf), deviation)
        state = outcome.state
    print("\n" + "\n".join(lines))
    for f in (1.0, 10.0, 21.0, 17.0, 5.0, 14.0):
        error, deviation = figures(plant, learner, state, f, seed=900 + int(f))
        print(f"{f:5.1f} Hz after the campaign: RMS(e) {error / SIGMA:.3f}, RMS(e_td) "
              f"{deviation / SIGMA:.3f} sigma")
        assert deviation <= 1.2 * SIGMA and error <= 3.0 * SIGMA, f
