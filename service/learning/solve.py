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


@dataclass(frozen=True)
class _ReducedBlock:
    """A block in the coordinates of the profiled problem: θ_b = rows·θ_a + (the fixed
    columns' own estimate, whose noise ``constant`` = tr(M_ff G_ff⁻¹) does not depend on
    the ridge)."""

    rows: FloatArray  # (n_b, a)
    moments: FloatArray  # (n_b, n_b)
    constant: float


def _noise_gain_squares(
    weights: FloatArray, eigenvalues: FloatArray, mu: float, gain_ratio: float,
    constants: FloatArray | None = None,
) -> FloatArray:
    """(γĉ)²·(Σ_i B_bi·λ_i/(λ_i + μ)² + c_b) per block b (weights B: (blocks, n))."""
    with np.errstate(divide="ignore", invalid="ignore"):
        factor = np.where(eigenvalues > 0.0, eigenvalues / (eigenvalues + mu) ** 2, np.inf)
        factor = np.where((eigenvalues <= 0.0) & (mu > 0.0), 0.0, factor)
        terms = np.where(weights > 0.0, weights * factor[np.newaxis, :], 0.0)
    total = terms.sum(axis=1)
    if constants is not None:
        total = total + constants
    result: FloatArray = gain_ratio * gain_ratio * total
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
    nuisance: Sequence[int] = (),
    unshrunk: Sequence[int] = (),
) -> BoundedSolution:
    """θ = (G + μD)⁻¹r with the smallest μ >= 0 that keeps every block's noise gain at or
    below ``noise_gain_limit``.

    ``nuisance`` columns (estimated, never applied: the position offset) are profiled out
    before the ridge and never shrunk: a penalised offset would push part of the trial's
    offset into applied terms (over a fraction of a cycle the constant and the first
    harmonics are nearly collinear), which the next trial would then see as an error.
    ``unshrunk`` columns (applied, but determined by the whole trial: the slope) are
    profiled out the same way and applied in full, for the same reason: a shrunk slope
    leaves the trial's slope mismatch (the rate-dependent slope, hundreds of times the
    noise at a new step frequency) in the ridge's bias −μ(G + μD)⁻¹Dθ, which the slope's
    correlation with the low harmonics over a finite trial moves into the applied
    harmonics (issue 19: RMS(e_td) 1.4 → 9.8× the floor at 10 Hz on classic CAN). Their
    noise still counts in every block's noise gain, exactly: the profiled right-hand side
    is uncorrelated with theirs, so cov θ_f = G_ff⁻¹ + K cov(θ_a) Kᵀ with K = G_ff⁻¹G_fa.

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
    full_eigenvalues = np.linalg.eigvalsh(scaled)
    condition = (
        float(full_eigenvalues[-1] / full_eigenvalues[0]) if full_eigenvalues[0] > 0 else math.inf
    )
    if refuse_ill_conditioned and full_eigenvalues[0] <= full_eigenvalues[-1] / MAX_CONDITION:
        raise IllConditioned(
            f"normal equations have condition number {condition:.3g} > "
            f"{MAX_CONDITION:.0e} after scaling: basis functions are nearly dependent on "
            "these samples (e.g. RBF combined with Fourier/constant, or samples too "
            "clustered)"
        )
    fixed_set = {int(k) for k in nuisance} | {int(k) for k in unshrunk}
    kept_columns = np.array([k for k in range(gram.shape[0]) if k not in fixed_set],
                            dtype=np.int64)
    fixed = np.array(sorted(fixed_set), dtype=np.int64)
    reduced_gram, reduced_rhs = gram, rhs
    coupling: FloatArray = np.zeros((0, kept_columns.size))
    fixed_covariance: FloatArray = np.zeros((0, 0))
    if fixed.size:
        # profile the fixed columns out: G_r = G_aa − G_af G_ff⁻¹ G_fa (the shrinkable
        # parameters' information once offset and slope are fitted exactly)
        g_ff = gram[np.ix_(fixed, fixed)]
        g_af = gram[np.ix_(kept_columns, fixed)]
        coupling = np.asarray(np.linalg.solve(g_ff, g_af.T), dtype=np.float64)  # K = G_ff⁻¹G_fa
        reduced_gram = gram[np.ix_(kept_columns, kept_columns)] - g_af @ coupling
        reduced_rhs = rhs[kept_columns] - coupling.T @ rhs[fixed]
        fixed_covariance = np.asarray(np.linalg.inv(g_ff), dtype=np.float64)  # of G_ff⁻¹r_f /σ²
    position = {int(c): i for i, c in enumerate(kept_columns)}
    fixed_position = {int(c): i for i, c in enumerate(fixed)}
    reduced_blocks = []
    for block in blocks:
        # θ_b = P_b θ_a + (the fixed columns' own estimate): rows of P_b pick a reduced
        # column, or are −K's row for a fixed column
        rows = np.zeros((block.columns.size, kept_columns.size))
        own = np.zeros(block.columns.size, dtype=bool)
        for i, c in enumerate(block.columns):
            if int(c) in position:
                rows[i, position[int(c)]] = 1.0
            else:
                rows[i] = -coupling[fixed_position[int(c)]]
                own[i] = True
        picked = [fixed_position[int(c)] for c in block.columns[own]]
        constant = float(np.sum(
            block.moments[np.ix_(own, own)] * fixed_covariance[np.ix_(picked, picked)]
        ))
        reduced_blocks.append(_ReducedBlock(rows, block.moments, constant))
    if kept_columns.size:
        theta_applied, ridge, after, plain, kept = _ridge_solve(
            reduced_gram, reduced_rhs, reduced_blocks, gain_ratio, noise_gain_limit
        )
    else:  # nothing to shrink (e.g. a slope-and-offset basis): plain least squares
        theta_applied, ridge, kept = np.zeros(0), 0.0, 1.0
        after = plain = tuple(
            gain_ratio * math.sqrt(max(block.constant, 0.0)) for block in reduced_blocks
        )
    theta = np.zeros(gram.shape[0])
    theta[kept_columns] = theta_applied
    if fixed.size:
        offset_rhs = rhs[fixed] - gram[np.ix_(fixed, kept_columns)] @ theta_applied
        theta[fixed] = np.linalg.solve(gram[np.ix_(fixed, fixed)], offset_rhs)
    return BoundedSolution(
        theta=theta,
        condition=condition,
        ridge=ridge,
        noise_gains=after,
        least_squares_noise_gains=plain,
        kept=kept,
    )


def _ridge_solve(
    gram: FloatArray,
    rhs: FloatArray,
    blocks: Sequence[_ReducedBlock],
    gain_ratio: float,
    noise_gain_limit: float,
) -> tuple[FloatArray, float, tuple[float, ...], tuple[float, ...], float]:
    """θ, μ/λ_max, noise gains after and without the ridge, and the kept fraction."""
    diagonal = np.diag(gram).copy()
    scale = 1.0 / np.sqrt(np.maximum(diagonal, np.finfo(float).tiny))
    scaled = gram * scale[:, np.newaxis] * scale[np.newaxis, :]
    eigenvalues, vectors = np.linalg.eigh(scaled)
    largest, smallest = float(eigenvalues[-1]), float(eigenvalues[0])
    floor_mu = largest / MAX_CONDITION if smallest <= largest / MAX_CONDITION else 0.0
    # B_bi = mean_r (Ψ_b S_b V_b)²_ri = diag(V_bᵀ S_b M_b S_b V_b)_i, M_b = Ψ_bᵀΨ_b / R
    weights = np.zeros((len(blocks), eigenvalues.shape[0]))
    scaled_vectors = scale[:, np.newaxis] * vectors
    for b, block in enumerate(blocks):
        # rows are mostly unit picks: multiply only the dense (fixed-column) rows
        dense = np.count_nonzero(block.rows, axis=1) != 1
        rotated = np.empty((block.rows.shape[0], vectors.shape[1]))
        picks = np.argmax(block.rows[~dense] != 0.0, axis=1)
        rotated[~dense] = block.rows[~dense, picks, np.newaxis] * scaled_vectors[picks]
        rotated[dense] = block.rows[dense] @ scaled_vectors
        weights[b] = np.einsum("ki,ki->i", rotated, block.moments @ rotated)
    weights = np.maximum(weights, 0.0)  # rounding of a positive semi-definite form
    constants = np.array([block.constant for block in blocks])
    plain = np.sqrt(_noise_gain_squares(weights, eigenvalues, 0.0, gain_ratio, constants))
    limit_sq = noise_gain_limit * noise_gain_limit

    def worst(mu: float) -> float:
        if not blocks:
            return 0.0
        return float(np.max(
            _noise_gain_squares(weights, eigenvalues, mu, gain_ratio, constants)
        ))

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
    theta: FloatArray = scale * (vectors @ ((vectors.T @ (scale * rhs)) * inverse))
    after = np.sqrt(_noise_gain_squares(weights, eigenvalues, mu, gain_ratio, constants))
    return (
        theta,
        mu / largest if mu > 0.0 else 0.0,
        tuple(float(g) for g in after),
        tuple(float(g) for g in plain),
        float(np.mean(kept_fraction)),
    )


def table_moments(terms: FloatArray) -> FloatArray:
    """ΨᵀΨ/R of table terms (2, L, n) (both shears, every entry): the ``NoiseBlock`` moments."""
    flat = terms.reshape(-1, terms.shape[-1])
    moments: FloatArray = flat.T @ flat / flat.shape[0]
    return moments
