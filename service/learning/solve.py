r"""Least squares whose update the data can support: the predicted noise of the update is
bounded, by a ridge when needed.

The least-squares estimate of the error coefficients has covariance σ²(ΦᵀΦ)⁻¹ under white
measurement noise σ. Applied with gain γ, that noise goes into the next trial's tables
and so, through the shear gain c ≈ ĉ, into its position. The **noise gain** of an update
is the RMS of that injected position noise per unit σ, over the table entries of both
shears:

.. math:: g^2 = (\gamma\hat c)^2\,\frac{1}{R}\operatorname{tr}\!\big(\Psi\,C\,\Psi^T\big),
          \qquad C = (G + \mu D)^{-1} G\,(G + \mu D)^{-1}

with Ψ the table terms of the parameters (R rows: every entry of s1 and s2), G = ΦᵀΦ,
D = diag(G) and μ the ridge (μ = 0: plain least squares, C = G⁻¹). The next trial's
RMS(e_td) is then about σ·√(1 + g²) instead of σ. When the least-squares update has
g above the limit (few samples per parameter, clustered angles), the smallest ridge μ that
meets the limit is used: every eigen-direction of the scaled Gram keeps the fraction
λ/(λ + μ) ∈ (0, 1] of its update, so the step γ·ĉ·λ/(λ + μ) stays inside the convergence
bound (0, 2) of the theorem and the poorly determined directions learn slowly instead of
injecting noise.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np
import numpy.typing as npt

from piezo_ilc.service.learning.errors import IllConditioned, NonFiniteData

FloatArray = npt.NDArray[np.float64]
IntArray = npt.NDArray[np.int64]

MAX_CONDITION = 1e10  # of the equilibrated Gram matrix; beyond, θ loses > 6 digits
BISECTION_STEPS = 80  # on log μ over 22 decades: μ to 1e-11 relative
RIDGE_SEARCH_DECADES = (-12.0, 10.0)  # μ / λ_max searched in 10^a … 10^b


@dataclass(frozen=True)
class NoiseBlock:
    """Parameters that build one set of tables, with their table terms.

    ``columns`` index θ; ``moments`` is ΨᵀΨ/R of those parameters, (n, n): Ψ the (R, n)
    dimensionless table terms (basis functions and δ functions at every table entry of
    both shears). Zero rows/columns (estimated-only parameters) are allowed.
    """

    columns: IntArray
    moments: FloatArray


@dataclass(frozen=True)
class BoundedSolution:
    """θ of the (possibly ridge-regularised) normal equations and what it costs in noise.

    ``ridge`` is μ relative to the largest eigenvalue of the scaled Gram (0: plain least
    squares); ``noise_gains`` per block after the ridge, ``least_squares_noise_gains``
    without it (inf where G is singular); ``kept`` the mean of λ/(λ + μ) over the
    eigen-directions (1: nothing shrunk).
    """

    theta: FloatArray
    condition: float
    ridge: float
    noise_gains: tuple[float, ...]
    least_squares_noise_gains: tuple[float, ...]
    kept: float

    @property
    def shrunk(self) -> bool:
        return self.ridge > 0.0


def _noise_gain_squares(
    weights: FloatArray, eigenvalues: FloatArray, mu: float, gain_ratio: float
) -> FloatArray:
    """(γĉ)²·Σ_i B_bi·λ_i/(λ_i + μ)² per block b (weights B: (blocks, n))."""
    with np.errstate(divide="ignore", invalid="ignore"):
        factor = np.where(eigenvalues > 0.0, eigenvalues / (eigenvalues + mu) ** 2, np.inf)
        factor = np.where((eigenvalues <= 0.0) & (mu > 0.0), 0.0, factor)
        terms = np.where(weights > 0.0, weights * factor[np.newaxis, :], 0.0)
    result: FloatArray = gain_ratio * gain_ratio * terms.sum(axis=1)
    return result


def solve_bounded(
    gram: FloatArray,
    rhs: FloatArray,
    blocks: Sequence[NoiseBlock],
    gain_ratio: float,
    noise_gain_limit: float,
    *,
    refuse_ill_conditioned: bool,
    names: Sequence[str] | None = None,
) -> BoundedSolution:
    """θ = (G + μD)⁻¹r with the smallest μ >= 0 that keeps every block's noise gain at or
    below ``noise_gain_limit``.

    Parameters
    ----------
    gram, rhs : the normal equations G = ΦᵀΦ (m, m) and r = Φᵀe (m,).
    blocks : parameter groups whose noise gain is bounded (one per set of tables).
    gain_ratio : γ·ĉ of the update the solution feeds.
    noise_gain_limit : g_max > 0.
    refuse_ill_conditioned : raise ``IllConditioned`` when the scaled Gram's condition
        number exceeds ``MAX_CONDITION`` (the paper's plain least squares); otherwise the
        ridge is at least λ_max / ``MAX_CONDITION``.
    names : parameter names for the message about a basis function zero on every sample.
    """
    if not (np.all(np.isfinite(gram)) and np.all(np.isfinite(rhs))):
        raise NonFiniteData("the normal equations contain NaN or infinite values")
    diagonal = np.diag(gram).copy()
    if np.any(diagonal <= 0.0):
        dead_index = np.flatnonzero(diagonal <= 0.0)[:5]
        dead = [names[k] for k in dead_index] if names is not None else dead_index.tolist()
        raise IllConditioned(f"basis functions {dead} are zero on every sample")
    scale = 1.0 / np.sqrt(diagonal)
    scaled = gram * scale[:, np.newaxis] * scale[np.newaxis, :]
    eigenvalues, vectors = np.linalg.eigh(scaled)
    largest, smallest = float(eigenvalues[-1]), float(eigenvalues[0])
    condition = largest / smallest if smallest > 0.0 else math.inf
    floor_mu = 0.0
    if smallest <= largest / MAX_CONDITION:
        if refuse_ill_conditioned:
            raise IllConditioned(
                f"normal equations have condition number {condition:.3g} > "
                f"{MAX_CONDITION:.0e} after scaling: basis functions are nearly dependent on "
                "these samples (e.g. RBF combined with Fourier/constant, or samples too "
                "clustered)"
            )
        floor_mu = largest / MAX_CONDITION
    # B_bi = mean_r (Ψ_b S_b V_b)²_ri = diag(V_bᵀ S_b M_b S_b V_b)_i, M_b = Ψ_bᵀΨ_b / R
    weights = np.zeros((len(blocks), eigenvalues.shape[0]))
    for b, block in enumerate(blocks):
        rotated = scale[block.columns, np.newaxis] * vectors[block.columns, :]
        weights[b] = np.einsum("ki,ki->i", rotated, block.moments @ rotated)
    weights = np.maximum(weights, 0.0)  # rounding of a positive semi-definite form
    plain = np.sqrt(_noise_gain_squares(weights, eigenvalues, 0.0, gain_ratio))
    limit_sq = noise_gain_limit * noise_gain_limit

    def worst(mu: float) -> float:
        if not blocks:
            return 0.0
        return float(np.max(_noise_gain_squares(weights, eigenvalues, mu, gain_ratio)))

    mu = floor_mu
    if worst(mu) > limit_sq:
        low = math.log10(max(floor_mu, largest * 10.0 ** RIDGE_SEARCH_DECADES[0]))
        high = math.log10(largest * 10.0 ** RIDGE_SEARCH_DECADES[1])
        for _ in range(BISECTION_STEPS):
            middle = 0.5 * (low + high)
            if worst(10.0**middle) > limit_sq:
                low = middle
            else:
                high = middle
        mu = 10.0**high
    positive = np.maximum(eigenvalues, 0.0)
    kept_fraction = positive / (positive + mu) if mu > 0.0 else np.ones_like(positive)
    with np.errstate(divide="ignore", invalid="ignore"):
        inverse = np.where(positive + mu > 0.0, 1.0 / (positive + mu), 0.0)
    theta = scale * (vectors @ ((vectors.T @ (scale * rhs)) * inverse))
    after = np.sqrt(_noise_gain_squares(weights, eigenvalues, mu, gain_ratio))
    return BoundedSolution(
        theta=theta,
        condition=condition,
        ridge=mu / largest if mu > 0.0 else 0.0,
        noise_gains=tuple(float(g) for g in after),
        least_squares_noise_gains=tuple(float(g) for g in plain),
        kept=float(np.mean(kept_fraction)),
    )


def table_moments(terms: FloatArray) -> FloatArray:
    """ΨᵀΨ/R of table terms (2, L, n) (both shears, every entry): the ``NoiseBlock`` moments."""
    flat = terms.reshape(-1, terms.shape[-1])
    moments: FloatArray = flat.T @ flat / flat.shape[0]
    return moments
