"""Reconstruction: exactness from m distinct angles, refusals, fast path = dense formula."""

from __future__ import annotations

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from piezo_ilc.service.learning import (
    ConstantBasis,
    FourierBasis,
    IllConditioned,
    IncompleteCycleCoverage,
    NonFiniteData,
    NormalEquations,
    PeriodicRBFBasis,
    SlopeBasis,
    TooFewDistinctAngles,
    dense_least_squares,
    design_matrix,
)
from piezo_ilc.service.learning.basis import BasisFamily

TWO_PI = 2 * np.pi


def _jittered_cycle(count: int, alpha0: float, jitter: np.ndarray) -> np.ndarray:
    """``count`` distinct angles over one cycle plus the closing angle α0 + 2π."""
    k = np.arange(count) + np.concatenate([[0.0], jitter[1:count]])
    return np.concatenate([alpha0 + TWO_PI * k / count, [alpha0 + TWO_PI]])


def _fit(families: list[BasisFamily], alpha: np.ndarray, error: np.ndarray) -> np.ndarray:
    equations = NormalEquations(families, origin=float(alpha[0]))
    equations.add(alpha, error)
    return equations.solve().theta


@settings(max_examples=40, deadline=None)
@given(
    harmonics=st.integers(1, 8),
    extra=st.integers(0, 20),
    alpha0=st.floats(-50.0, 50.0),
    seed=st.integers(0, 2**32 - 1),
)
def test_exact_reconstruction_from_at_least_m_distinct_angles(
    harmonics: int, extra: int, alpha0: float, seed: int
) -> None:
    rng = np.random.default_rng(seed)
    families: list[BasisFamily] = [FourierBasis(harmonics), SlopeBasis(), ConstantBasis()]
    m = 2 * harmonics + 2
    alpha = _jittered_cycle(m + extra, alpha0, rng.uniform(0.0, 0.3, m + extra))
    theta = rng.standard_normal(m) * 1e-8
    error = design_matrix(families, alpha, float(alpha[0])) @ theta
    np.testing.assert_allclose(_fit(families, alpha, error), theta, rtol=0, atol=1e-8 * 1e-6)


@settings(max_examples=30, deadline=None)
@given(harmonics=st.integers(1, 8), missing=st.integers(1, 5), seed=st.integers(0, 2**32 - 1))
def test_refuses_fewer_distinct_angles_than_basis_functions(
    harmonics: int, missing: int, seed: int
) -> None:
    rng = np.random.default_rng(seed)
    families: list[BasisFamily] = [FourierBasis(harmonics), SlopeBasis(), ConstantBasis()]
    m = 2 * harmonics + 2
    count = max(m - missing, 1)
    base = _jittered_cycle(count, 0.0, rng.uniform(0.0, 0.3, count))
    # many samples, but repeating the same few angles cycle after cycle
    alpha = np.sort(np.concatenate([base + TWO_PI * c for c in range(3)]))
    with pytest.raises(TooFewDistinctAngles, match=f"for {m} basis functions"):
        _fit(families, alpha, np.zeros_like(alpha))


def test_refuses_a_trial_that_misses_part_of_the_cycle() -> None:
    alpha = np.linspace(0.0, 0.9 * TWO_PI, 5000)
    with pytest.raises(IncompleteCycleCoverage, match=r"0\.9000 of a commutation cycle"):
        _fit([FourierBasis(5), SlopeBasis()], alpha, np.zeros_like(alpha))


def test_refuses_non_finite_data() -> None:
    alpha = np.linspace(0.0, 2 * TWO_PI, 500)
    error = np.zeros_like(alpha)
    error[7] = np.nan
    with pytest.raises(NonFiniteData):
        _fit([FourierBasis(3)], alpha, error)
    alpha[3] = np.inf
    with pytest.raises(NonFiniteData):
        _fit([FourierBasis(3)], alpha, np.zeros_like(alpha))


def test_refuses_nearly_dependent_basis() -> None:
    # broad RBFs plus a constant: the RBFs sum to (almost) a constant
    alpha = np.linspace(0.0, 3 * TWO_PI, 20000)
    families: list[BasisFamily] = [PeriodicRBFBasis(16, TWO_PI / 16), ConstantBasis()]
    with pytest.raises(IllConditioned, match="condition number"):
        _fit(families, alpha, np.sin(alpha))


def test_refuses_samples_clustered_in_one_spot_of_the_cycle() -> None:
    # covers 2π once at the ends, but all other samples sit in a 0.1 rad window
    alpha = np.concatenate([[0.0], np.linspace(1.0, 1.1, 4000), [TWO_PI]])
    with pytest.raises(IllConditioned):
        _fit([FourierBasis(20), ConstantBasis()], alpha, np.zeros_like(alpha))


@pytest.mark.parametrize(
    "families",
    [
        [FourierBasis(100), SlopeBasis(), ConstantBasis()],
        [FourierBasis(7), PeriodicRBFBasis(5, 0.2), SlopeBasis()],
        [PeriodicRBFBasis(24, TWO_PI / 48), SlopeBasis(), ConstantBasis()],
        [SlopeBasis(), FourierBasis(30)],
    ],
    ids=["fourier100+slope+const", "fourier+rbf+slope", "rbf-only", "slope-first"],
)
def test_streaming_fit_matches_dense_lstsq(families: list[BasisFamily]) -> None:
    rng = np.random.default_rng(4)
    n = 30_000
    f_alpha = np.repeat([1.0, 10.0, 21.0, 17.0], n // 4)
    alpha = 2.1 + TWO_PI * np.cumsum(f_alpha) / 10_000.0
    error = 1e-8 * np.sin(3 * alpha + 0.4) + 3e-9 * np.cos(29 * alpha) + 1e-10 * alpha
    error = error + 1e-9 * rng.standard_normal(n)
    dense = dense_least_squares(families, alpha, error, float(alpha[0]))
    fast = _fit(families, alpha, error)
    assert np.linalg.norm(fast - dense) <= 1e-8 * np.linalg.norm(dense)


def test_chunking_does_not_change_the_fit() -> None:
    rng = np.random.default_rng(5)
    alpha = np.cumsum(rng.uniform(0.0, 0.02, 40_000))
    error = 1e-8 * np.cos(2 * alpha) + 1e-9 * rng.standard_normal(alpha.shape[0])
    families: list[BasisFamily] = [FourierBasis(40), SlopeBasis(), ConstantBasis()]
    whole = _fit(families, alpha, error)
    pieces = NormalEquations(families, origin=float(alpha[0]))
    for chunk in np.array_split(np.arange(alpha.shape[0]), 7):
        pieces.add(alpha[chunk], error[chunk])
    np.testing.assert_allclose(pieces.solve().theta, whole, rtol=1e-10, atol=1e-22)


@pytest.mark.parametrize(
    ("count", "width"),
    [(200, TWO_PI / 400), (15, TWO_PI / 30), (8, 0.3)],
    ids=["narrow-200", "band-just-fits", "too-wide-for-a-band"],
)
def test_banded_rbf_fit_matches_dense_lstsq(count: int, width: float) -> None:
    family = PeriodicRBFBasis(count, width)
    rng = np.random.default_rng(count)
    alpha = np.cumsum(rng.uniform(0.0, 0.01, 20_000)) - 3.0
    error = (
        1e-8 * np.sin(alpha) + 2e-9 * np.cos(5 * alpha) + 1e-10 * rng.standard_normal(alpha.size)
    )
    families: list[BasisFamily] = [family, SlopeBasis()]
    dense = dense_least_squares(families, alpha, error, float(alpha[0]))
    fast = _fit(families, alpha, error)
    assert np.linalg.norm(fast - dense) <= 1e-8 * np.linalg.norm(dense)
    columns, values = family.band(alpha[:100])
    if family.banded:
        assert columns.shape[1] == 2 * family.band_half_width + 1 <= count
        # every entry left out of the band is negligible
        full = family.evaluate(alpha[:100])
        mask = np.zeros_like(full, dtype=bool)
        np.put_along_axis(mask, columns, True, axis=1)
        assert np.max(full[~mask], initial=0.0) < 1e-17
        np.testing.assert_allclose(np.take_along_axis(full, columns, axis=1), values, rtol=1e-14)
