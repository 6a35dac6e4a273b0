r"""Streaming least-squares reconstruction of a trial's error on a list of basis families.

The fit accumulates the normal equations :math:`G = \Phi^T\Phi`, :math:`r = \Phi^T e` chunk by
chunk, so memory is bounded by the basis size, not the trial length.

Fourier fast path. Every Gram entry of a Fourier family is a sum of cos/sin of a multiple
of α, e.g. :math:`\sum_k \cos i\alpha_k \cos j\alpha_k = \tfrac12(C_{i-j} + C_{i+j})` with
:math:`C_n + iS_n = \sum_k e^{in\alpha_k}`. Those exponential sums (for n ≤ 2M, with weights
1, e, and each non-Fourier column) are computed as a Taylor-expanded non-uniform DFT: each
angle is written :math:`\alpha_k = \beta_b + h t_k` with :math:`\beta_b = hb` the nearest of B
grid points (h = 2π/B, |t| ≤ ½), then
:math:`\sum_k w_k e^{in\alpha_k}
= \sum_{p} \frac{(inh)^p}{p!} \sum_b e^{inhb} \sum_{k\in b} w_k t_k^p`.
The inner sums are per-bin moments (bincount, O(N·P)), the middle sum an FFT over B bins.
With B ≥ 32·n_max and P = 9, the truncation error is below 3e-17 relative.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass
from typing import Any

import numpy as np
import numpy.typing as npt
import scipy.sparse

from piezo_ilc.service.learning.basis import (
    BasisFamily,
    ConstantBasis,
    FourierBasis,
    PeriodicRBFBasis,
    total_size,
)
from piezo_ilc.service.learning.design import TWO_PI
from piezo_ilc.service.learning.errors import (
    IllConditioned,
    IncompleteCycleCoverage,
    MalformedTrial,
    NonFiniteData,
    TooFewDistinctAngles,
)
from piezo_ilc.service.learning.solve import BoundedSolution

FloatArray = npt.NDArray[np.float64]

TAYLOR_ORDER = 9  # (π/32)^10 / 10! < 3e-17: the expansion is exact to double precision
BINS_PER_HARMONIC = 32  # B ≥ 32·n_max keeps n·h·|t| ≤ π/32 for every needed multiple n
MAX_CONDITION = 1e10  # of the equilibrated Gram matrix; beyond, θ loses > 6 digits
COVERAGE_TOLERANCE = 1e-3  # a trial may miss this fraction of a cycle (sampling granularity)
ANGLE_RESOLUTION = 1e-9  # [rad] angles closer than this (mod 2π) count as one distinct angle
DEFAULT_CHUNK = 1 << 16  # samples per accumulation step: bounded temporaries, few calls


class ExponentialSums:
    """Streaming Σ_k w_{r,k}·e^{inα_k}, n = 0…n_max, for several weight rows r.

    Each angle is α_k = β_b + h·t_k with β_b the nearest of B grid points (h = 2π/B,
    |t| ≤ ½); per-bin moments Σ w·t^p (p ≤ ``TAYLOR_ORDER``) are accumulated by
    ``bincount`` and combined, once, by an FFT over the bins with the Taylor factors
    (inh)^p/p!. Exact to double precision for B ≥ 32·n_max.
    """

    def __init__(self, n_max: int, rows: int) -> None:
        self.n_max = int(n_max)
        self.rows = int(rows)
        self.bins = 1 << max(6, math.ceil(math.log2(BINS_PER_HARMONIC * max(self.n_max, 1))))
        self._moments = np.zeros((self.rows, TAYLOR_ORDER + 1, self.bins))

    def add(self, wrapped: FloatArray, weights: FloatArray) -> None:
        """Accumulate angles in [0, 2π) (N,) with one weight per row and sample (rows, N)."""
        scaled = wrapped * (self.bins / TWO_PI)
        nearest = np.rint(scaled)
        t = scaled - nearest  # in [-1/2, 1/2]
        index = nearest.astype(np.int64) % self.bins
        rows = weights.shape[0]
        flat_index = (index[np.newaxis, :] + self.bins * np.arange(rows)[:, np.newaxis]).ravel()
        power = np.ones_like(t)
        for p in range(TAYLOR_ORDER + 1):
            sums = np.bincount(flat_index, (weights * power).ravel(), minlength=rows * self.bins)
            self._moments[:, p, :] += sums.reshape(rows, self.bins)
            power = power * t

    def sums(self) -> npt.NDArray[np.complex128]:
        """Σ_k w_k e^{inα_k} for n = 0…n_max, every weight row: shape (rows, n_max + 1)."""
        h = TWO_PI / self.bins
        # Σ_b x_b e^{+inhb} of real x is conj(rfft(x)[n]); only n ≤ n_max < B/2 is needed
        grid_sums = np.conj(np.fft.rfft(self._moments, axis=-1)[:, :, : self.n_max + 1])
        n = np.arange(self.n_max + 1)
        p = np.arange(TAYLOR_ORDER + 1)
        factorial = np.array([math.factorial(int(k)) for k in p], dtype=np.float64)
        coef = (1j * h * n[np.newaxis, :]) ** p[:, np.newaxis] / factorial[:, np.newaxis]
        sums: npt.NDArray[np.complex128] = np.einsum("wpn,pn->wn", grid_sums, coef)
        return sums


def fourier_gram_block(sums: npt.NDArray[np.complex128], harmonics: int) -> FloatArray:
    """Σ_k w_k·[cos iα_k; sin iα_k][cos jα_k; sin jα_k]ᵀ, (2M, 2M), from the weighted
    exponential sums C_n + iS_n = Σ w e^{inα}, n = 0…2M (product-to-sum identities)."""
    c, s = sums.real, sums.imag
    i = np.arange(1, harmonics + 1)
    diff = i[:, np.newaxis] - i[np.newaxis, :]
    total = i[:, np.newaxis] + i[np.newaxis, :]
    s_diff = np.sign(diff) * s[np.abs(diff)]
    cc = 0.5 * (c[np.abs(diff)] + c[total])
    ss = 0.5 * (c[np.abs(diff)] - c[total])
    cs = 0.5 * (s[total] - s_diff)  # Σ cos(iα) sin(jα)
    block: FloatArray = np.block([[cc, cs], [cs.T, ss]])
    return block


def fourier_projection(sums: npt.NDArray[np.complex128], harmonics: int) -> FloatArray:
    """Σ_k w_k·[cos iα_k, sin iα_k] (i = 1…M) from Σ w e^{inα}; rows of ``sums`` stay rows."""
    part = sums[..., 1 : harmonics + 1]
    projection: FloatArray = np.concatenate([part.real, part.imag], axis=-1)
    return projection


@dataclass(frozen=True)
class FitResult:
    """Solution of one reconstruction: θ (m,), condition number of the scaled Gram.

    ``ridge`` > 0 when the least-squares update would have added more noise than allowed
    (``service.learning.solve``); ``noise_gain`` is the predicted RMS position noise the
    update adds per unit of measurement noise, ``least_squares_noise_gain`` the same
    without the ridge.
    """

    theta: FloatArray
    condition: float
    sample_count: int
    residual_rms: float
    ridge: float = 0.0
    noise_gain: float = 0.0
    least_squares_noise_gain: float = 0.0


def residual_rms(
    gram: FloatArray, rhs: FloatArray, theta: FloatArray, sum_e2: float, count: int
) -> float:
    """RMS of e − Φθ from the normal equations: ‖e‖² − 2θᵀr + θᵀGθ over N samples."""
    residual = sum_e2 - 2.0 * float(theta @ rhs) + float(theta @ (gram @ theta))
    return math.sqrt(max(residual, 0.0) / max(count, 1))


def bounded_fit_result(
    solution: BoundedSolution, gram: FloatArray, rhs: FloatArray, sum_e2: float, count: int
) -> FitResult:
    """The ``FitResult`` of a bounded solve of (G, r) from ``count`` samples (Σe² = sum_e2);
    its noise gains are the worst block's."""
    return FitResult(
        theta=solution.theta,
        condition=solution.condition,
        sample_count=count,
        residual_rms=residual_rms(gram, rhs, solution.theta, sum_e2, count),
        ridge=solution.ridge,
        noise_gain=max(solution.noise_gains, default=0.0),
        least_squares_noise_gain=max(solution.least_squares_noise_gains, default=0.0),
    )


class NormalEquations:
    """Streaming accumulator of the normal equations of ``families``.

    Non-periodic families are evaluated at α − ``origin`` (the trial's first angle, where
    the error is zero by construction); periodic ones at α itself.
    """

    def __init__(self, families: Sequence[BasisFamily], origin: float = 0.0) -> None:
        if not families:
            raise IllConditioned("no basis families: nothing to fit")
        self.families = tuple(families)
        self.size = total_size(self.families)
        self.origin = float(origin)
        offsets = np.cumsum([0] + [f.size for f in self.families])
        fourier_at = next(
            (i for i, f in enumerate(self.families) if isinstance(f, FourierBasis)), None
        )
        self._fourier: FourierBasis | None = None
        self._fourier_columns = np.zeros(0, dtype=np.int64)
        dense_columns: list[int] = []
        self._dense_families: list[tuple[BasisFamily, int]] = []
        for i, family in enumerate(self.families):
            cols = range(int(offsets[i]), int(offsets[i + 1]))
            if i == fourier_at:
                assert isinstance(family, FourierBasis)
                self._fourier = family
                self._fourier_columns = np.arange(offsets[i], offsets[i + 1])
            else:
                self._dense_families.append((family, len(dense_columns)))
                dense_columns.extend(cols)
        self._dense_columns = np.asarray(dense_columns, dtype=np.int64)
        # narrow RBFs without a Fourier family: accumulate ΦᵀΦ from a sparse Φ
        self._banded = any(
            isinstance(f, PeriodicRBFBasis) and f.banded for f, _ in self._dense_families
        )
        m_dense = len(dense_columns)
        self._g_dense = np.zeros((m_dense, m_dense))
        self._r_dense = np.zeros(m_dense)
        self._sums: ExponentialSums | None = None
        if self._fourier is not None:
            # weight rows: 0 = ones, 1 = error, 2… = dense columns other than the constant
            # (whose weights are the ones of row 0: one pass over the data fewer)
            constant = np.zeros(m_dense, dtype=bool)
            for family, first in self._dense_families:
                if isinstance(family, ConstantBasis):
                    constant[first : first + family.size] = True
            self._own_row = ~constant
            rows = np.zeros(m_dense, dtype=np.int64)
            rows[self._own_row] = 2 + np.arange(int(self._own_row.sum()))
            self._weight_row = rows  # row of each dense column (0 for the constant)
            self._sums = ExponentialSums(
                2 * self._fourier.harmonics, 2 + int(self._own_row.sum())
            )
        self.sample_count = 0
        self._sum_e2 = 0.0
        self._alpha_min = math.inf
        self._alpha_max = -math.inf
        self._distinct = np.zeros(0, dtype=np.int64)
        self._enough_distinct = False

    def _sparse_phi(self, alpha: FloatArray) -> Any:
        """Φ of the dense families as a CSR matrix: narrow RBFs contribute only their band,
        so ΦᵀΦ costs O(N·K²) instead of O(N·m²)."""
        n = alpha.shape[0]
        rows, cols, values = [], [], []
        for family, first in self._dense_families:
            if isinstance(family, PeriodicRBFBasis) and family.banded:
                columns, block = family.band(alpha)
                rows.append(np.repeat(np.arange(n), columns.shape[1]))
                cols.append(first + columns.ravel())
                values.append(block.ravel())
            else:
                block = family.evaluate(alpha if family.periodic else alpha - self.origin)
                rows.append(np.repeat(np.arange(n), family.size))
                cols.append(first + np.tile(np.arange(family.size), n))
                values.append(block.ravel())
        shape = (n, self._g_dense.shape[0])
        return scipy.sparse.csr_matrix(
            (np.concatenate(values), (np.concatenate(rows), np.concatenate(cols))), shape=shape
        )

    def _dense_phi(self, alpha: FloatArray) -> FloatArray:
        blocks = [
            f.evaluate(alpha if f.periodic else alpha - self.origin)
            for f, _ in self._dense_families
        ]
        if not blocks:
            return np.zeros((alpha.shape[0], 0))
        return np.concatenate(blocks, axis=1)

    def add(self, alpha: npt.ArrayLike, error: npt.ArrayLike) -> None:
        """Accumulate samples (α_k [rad], e_k [m]); 1-D arrays of equal length."""
        a = np.asarray(alpha, dtype=np.float64)
        e = np.asarray(error, dtype=np.float64)
        if a.ndim != 1 or e.shape != a.shape:
            raise MalformedTrial(
                f"alpha and error must be 1-D of equal length, got {a.shape}, {e.shape}"
            )
        if not (np.all(np.isfinite(a)) and np.all(np.isfinite(e))):
            raise NonFiniteData("alpha or error contains NaN or infinite values")
        for start in range(0, a.shape[0], DEFAULT_CHUNK):
            self._add_chunk(a[start : start + DEFAULT_CHUNK], e[start : start + DEFAULT_CHUNK])

    def _add_chunk(self, a: FloatArray, e: FloatArray) -> None:
        if a.shape[0] == 0:
            return
        self.sample_count += a.shape[0]
        self._sum_e2 += float(e @ e)
        self._alpha_min = min(self._alpha_min, float(a.min()))
        self._alpha_max = max(self._alpha_max, float(a.max()))
        wrapped = np.mod(a, TWO_PI)
        if not self._enough_distinct:
            # α and α + 2π wrap to floats a few ulps apart: compare on a fixed grid
            steps = round(TWO_PI / ANGLE_RESOLUTION)
            keys = np.mod(np.rint(wrapped / ANGLE_RESOLUTION).astype(np.int64), steps)
            self._distinct = np.union1d(self._distinct, keys)
            self._enough_distinct = self._distinct.shape[0] >= self.size
            if self._enough_distinct:
                self._distinct = np.zeros(0, dtype=np.int64)
        if self._fourier is None and self._banded:
            sparse_phi = self._sparse_phi(a)
            self._g_dense += (sparse_phi.T @ sparse_phi).toarray()
            self._r_dense += sparse_phi.T @ e
            return
        phi_d = self._dense_phi(a)
        self._g_dense += phi_d.T @ phi_d
        self._r_dense += phi_d.T @ e
        if self._sums is None:
            return
        weights = np.concatenate([np.ones((1, a.shape[0])), e[np.newaxis], phi_d.T[self._own_row]])
        self._sums.add(wrapped, weights)

    def system(self) -> tuple[FloatArray, FloatArray]:
        """The accumulated (G, r) in θ order."""
        m = self.size
        gram = np.zeros((m, m))
        rhs = np.zeros(m)
        dc = self._dense_columns
        gram[np.ix_(dc, dc)] = self._g_dense
        rhs[dc] = self._r_dense
        if self._fourier is not None and self._sums is not None:
            harmonics = self._fourier.harmonics
            sums = self._sums.sums()
            fc = self._fourier_columns
            gram[np.ix_(fc, fc)] = fourier_gram_block(sums[0], harmonics)
            rhs[fc] = fourier_projection(sums[1], harmonics)
            cross_block = fourier_projection(sums[self._weight_row], harmonics)  # (dense, 2M)
            gram[np.ix_(dc, fc)] = cross_block
            gram[np.ix_(fc, dc)] = cross_block.T
        return gram, rhs

    @property
    def sum_squared_error(self) -> float:
        """Σ e² of the samples added so far [m²]."""
        return self._sum_e2

    def check(self) -> None:
        """Raise the specific LearningError when the data cannot support the fit."""
        if self.sample_count == 0:
            raise MalformedTrial("no samples")
        span = self._alpha_max - self._alpha_min
        if any(f.periodic for f in self.families) and span < TWO_PI * (1.0 - COVERAGE_TOLERANCE):
            raise IncompleteCycleCoverage(
                f"the trial covers {span / TWO_PI:.4f} of a commutation cycle; periodic basis "
                "functions need a whole cycle (0 → 2π) to be determined"
            )
        if not self._enough_distinct:
            raise TooFewDistinctAngles(
                f"{self._distinct.shape[0]} distinct sample angles (mod 2π) for {self.size} "
                "basis functions: the least-squares fit is not unique"
            )

    def solve(self) -> FitResult:
        """θ = G⁻¹r after the data checks, on the equilibrated Gram with a rank check."""
        self.check()
        gram, rhs = self.system()
        diagonal = np.diag(gram).copy()
        if np.any(diagonal <= 0.0):
            names = [n for f in self.families for n in f.names]
            dead = [names[k] for k in np.flatnonzero(diagonal <= 0.0)[:5]]
            raise IllConditioned(f"basis functions {dead} are zero on every sample")
        scale = 1.0 / np.sqrt(diagonal)
        scaled = gram * scale[:, np.newaxis] * scale[np.newaxis, :]
        eigenvalues, vectors = np.linalg.eigh(scaled)
        largest, smallest = float(eigenvalues[-1]), float(eigenvalues[0])
        if smallest <= largest / MAX_CONDITION:
            condition = largest / smallest if smallest > 0.0 else math.inf
            raise IllConditioned(
                f"normal equations have condition number {condition:.3g} > {MAX_CONDITION:.0e} "
                "after scaling: basis functions are nearly dependent on these samples "
                "(e.g. RBF combined with Fourier/constant, or samples too clustered)"
            )
        theta = scale * (vectors @ ((vectors.T @ (scale * rhs)) / eigenvalues))
        residual = max(self._sum_e2 - float(theta @ rhs), 0.0)  # ‖e‖² − θᵀr at the optimum
        return FitResult(
            theta=theta,
            condition=largest / smallest,
            sample_count=self.sample_count,
            residual_rms=math.sqrt(residual / self.sample_count),
        )


def design_matrix(families: Sequence[BasisFamily], alpha: FloatArray, origin: float) -> FloatArray:
    """Φ built explicitly (N, m), non-periodic families at α − origin (reference path)."""
    a = np.asarray(alpha, dtype=np.float64)
    return np.concatenate([f.evaluate(a if f.periodic else a - origin) for f in families], axis=1)


def dense_least_squares(
    families: Sequence[BasisFamily], alpha: FloatArray, error: FloatArray, origin: float
) -> FloatArray:
    """The naive formula: Φ explicit, ``numpy.linalg.lstsq`` (for tests and the benchmark)."""
    phi = design_matrix(families, alpha, origin)
    theta, _, rank, _ = np.linalg.lstsq(phi, np.asarray(error, dtype=np.float64), rcond=None)
    if rank < phi.shape[1]:
        raise IllConditioned(f"design matrix has rank {rank} < {phi.shape[1]}")
    return np.asarray(theta, dtype=np.float64)
