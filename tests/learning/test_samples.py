"""Checks of a recording before learning, the step-frequency estimate, and the per-knot
normal equations against an explicit design matrix."""

from __future__ import annotations

import numpy as np
import pytest

from piezo_ilc.service.learning import (
    FourierBasis,
    ImplausibleTrial,
    InvalidTimeColumn,
    MalformedTrial,
    NonFiniteData,
    NonMonotonicAngle,
    SlopeBasis,
    WaveformDesign,
    knot_weights,
    step_frequency,
    trial_samples,
)
from piezo_ilc.service.learning.knot_fit import KnotNormalEquations, slope_regressors

KAPPA = 3e-7


def recording(n: int = 4000, rate: float = 1000.0, f: float = 5.0) -> tuple[np.ndarray, ...]:
    t = np.arange(n) / rate
    alpha = 2 * np.pi * f * t
    return t, alpha, KAPPA * alpha + 1e-8 * np.sin(alpha)


def test_a_good_recording_passes_with_its_step_frequency() -> None:
    t, alpha, y = recording()
    samples = trial_samples(t, alpha, y, KAPPA)
    assert samples.direction == 1 and samples.sample_rate_hz == pytest.approx(1000.0)
    np.testing.assert_allclose(samples.step_frequency_hz, 5.0, rtol=1e-12)
    back = trial_samples(t, -alpha, -y, KAPPA)
    assert back.direction == -1 and np.allclose(back.step_frequency_hz, -5.0)


def test_step_frequency_follows_steps_and_uneven_sampling() -> None:
    rng = np.random.default_rng(1)
    blocks = np.arange(3000) * 10 + rng.integers(0, 10, 3000)  # dithered 1 kHz
    t = blocks / 10_000.0
    f = np.where(t < 1.5, 2.0, 12.0)
    alpha = 2 * np.pi * np.concatenate([[0.0], np.cumsum(f[:-1] * np.diff(t))])
    quantised = np.round(alpha / (2 * np.pi / 65536)) * (2 * np.pi / 65536)  # wire angle
    estimate = step_frequency(t, quantised)
    away = np.abs(t - 1.5) > 0.006  # ±5 ms window around the step
    np.testing.assert_allclose(estimate[away], f[away], rtol=2e-3)


@pytest.mark.parametrize(
    ("change", "error", "match"),
    [
        (lambda t, a, y: (t[:-1], a, y), MalformedTrial, "equal lengths"),
        (lambda t, a, y: (np.where(t == t[9], np.inf, t), a, y), NonFiniteData, "time is NaN"),
        (lambda t, a, y: (t, np.where(a == a[5], np.nan, a), y), NonFiniteData, "alpha"),
        (lambda t, a, y: (t[::-1], a, y), InvalidTimeColumn, "does not increase"),
        (lambda t, a, y: (np.concatenate([t[:10], t[10:] + 100.0]), a, y), InvalidTimeColumn,
         "a gap of"),
        (lambda t, a, y: (np.concatenate([t[:10], t[9:-1] + 1e-9]), a, y), InvalidTimeColumn,
         "not consistent"),
        (lambda t, a, y: (t * 1000.0, a, y), InvalidTimeColumn, "in seconds"),
        (lambda t, a, y: (t, np.zeros_like(a), y), NonMonotonicAngle, "does not move"),
        (lambda t, a, y: (t, np.concatenate([a[:50], a[50:] - 1.0]), y), NonMonotonicAngle,
         "reverses at sample 50"),
        (lambda t, a, y: (t, a, y * 1e9), ImplausibleTrial, "nanometres"),
        (lambda t, a, y: (t, a, y * 1e3), ImplausibleTrial, "millimetres"),
        (lambda t, a, y: (t, a, -y), ImplausibleTrial, "against alpha"),
        (lambda t, a, y: (t, a, y + 1e-6 * np.sin(37 * a)), ImplausibleTrial, "do not belong"),
        (lambda t, a, y: (t.reshape(-1, 2), a, y), MalformedTrial, "1-D"),
        (lambda t, a, y: (t[:1], a[:1], y[:1]), MalformedTrial, "at least 2"),
    ],
)
def test_each_check_names_what_is_wrong(change: object, error: type, match: str) -> None:
    assert callable(change)
    with pytest.raises(error, match=match):
        trial_samples(*change(*recording()), KAPPA)


def test_knot_equations_fast_path_equals_an_explicit_design_matrix() -> None:
    rng = np.random.default_rng(4)
    t = np.arange(6000) / 2000.0
    f = 1.0 + 6.0 * t
    alpha = 2 * np.pi * np.concatenate([[0.0], np.cumsum(f[:-1]) / 2000.0])
    weights = knot_weights([1.0, 3.0, 19.0], f)
    regressors = slope_regressors(alpha, weights, WaveformDesign())
    error = rng.normal(size=t.size)
    families = [FourierBasis(6), SlopeBasis()]
    fast = KnotNormalEquations(families, 3, constant=True)
    fast.add(alpha, error, weights, regressors)
    columns = []
    phi = FourierBasis(6).evaluate(alpha)
    for j in range(3):
        columns += [weights[:, j : j + 1] * phi, regressors[:, j : j + 1]]
    design = np.concatenate([*columns, np.ones((t.size, 1))], axis=1)
    gram, rhs = fast.system()
    np.testing.assert_allclose(gram, design.T @ design, rtol=1e-10, atol=1e-9)
    np.testing.assert_allclose(rhs, design.T @ error, rtol=1e-10, atol=1e-9)
    # constant weights: the slope regressor is w·(α − α₀), the single-table one
    constant = slope_regressors(alpha, np.ones((t.size, 1)), WaveformDesign())
    np.testing.assert_allclose(constant[:, 0], alpha - alpha[0], rtol=0, atol=1e-12)
