r"""Normal equations of a trial whose step frequency varies: one θ per knot.

Between knots the board runs the blend u(α, f) = Σ_j w_j(f)·u_j(α) (``knots.knot_weights``),
so the error of a trial in which f_α varies is, for the periodic families,

.. math:: e_k \approx -c\sum_j w_j(f_k)\,\Phi(\alpha_k)\,\theta_j - d(\alpha_k, f_k)

and the regressors of knot j's periodic coefficients are w_j(f_k)·φ_i(α_k). The slope goes
in through the δ functions, whose effect accumulates along the trial: while group g carries
the mover follows its tip, so the position the slope coefficient of knot j contributes is the
telescoping sum of w_j·δ_g over the carry segments (handover at mid-takeover),
:func:`slope_regressors`; for constant weights it is w_j·(α − α₀), the single-table
regressor. The constant (a position offset) is one column shared by all knots.

Gram entries of the Fourier blocks are weighted exponential sums (``fit.ExponentialSums``):
block (j, j') with weights w_j·w_j' (only neighbouring knots overlap), Fourier × slope/
constant with w_j·r_j', right-hand side with w_j·e. Other periodic families (RBF) are
accumulated from an explicit Φ, chunk by chunk.
"""

from __future__ import annotations

import math
from collections.abc import Sequence

import numpy as np
import numpy.typing as npt

from piezo_ilc.service.learning.basis import BasisFamily, FourierBasis, SlopeBasis
from piezo_ilc.service.learning.delta import unit_delta
from piezo_ilc.service.learning.design import TWO_PI, WaveformDesign
from piezo_ilc.service.learning.errors import MalformedTrial
from piezo_ilc.service.learning.fit import (
    DEFAULT_CHUNK,
    ExponentialSums,
    fourier_gram_block,
    fourier_projection,
)

FloatArray = npt.NDArray[np.float64]


def slope_regressors(alpha: FloatArray, weights: FloatArray, design: WaveformDesign) -> FloatArray:
    """Position per unit slope coefficient of each knot along a trial, (N, K) [rad].

    Parameters
    ----------
    alpha : (N,) unwrapped angles of the trial, monotone (either direction).
    weights : (N, K) knot weights of every sample.
    design : the waveform design (contact windows: which group carries where).

    Returns
    -------
    ndarray, shape (N, K)
        r_j(α_k), zero at the first sample; w_j·(α_k − α₀) when w_j is constant.
    """
    # handovers at mid-takeover: α_h = π − T/2 + nπ; segment n even: group 2 carries
    first = math.pi - 0.5 * design.takeover
    segment = np.floor((alpha - first) / math.pi).astype(np.int64)
    group = np.where(segment % 2 == 0, 1, 0)
    deltas = np.stack([unit_delta(alpha, design, 0), unit_delta(alpha, design, 1)])
    own = deltas[group, np.arange(alpha.shape[0])]  # δ of the carrying group at each sample
    values = weights * own[:, np.newaxis]
    regressors: FloatArray = values - values[0]
    start, end = int(segment[0]), int(segment[-1])
    if start == end:
        return regressors
    step = 1 if end > start else -1
    # boundary n between segments n−1 and n, crossed in the trial's direction
    crossed = np.arange(start + 1, end + 1) if step > 0 else np.arange(start, end, -1)
    boundary = first + crossed * math.pi
    ascending = alpha if step > 0 else alpha[::-1]
    position = np.interp(boundary, ascending, np.arange(alpha.shape[0])[:: step])
    below = np.clip(np.floor(position).astype(np.int64), 0, alpha.shape[0] - 1)
    above = np.clip(below + 1, 0, alpha.shape[0] - 1)
    fraction = (position - below)[:, np.newaxis]
    at_boundary = weights[below] * (1.0 - fraction) + weights[above] * fraction
    old_group = np.where((crossed - (1 if step > 0 else 0)) % 2 == 0, 1, 0)
    new_group = 1 - old_group
    delta_old = np.where(old_group == 0, unit_delta(boundary, design, 0),
                         unit_delta(boundary, design, 1))
    delta_new = np.where(new_group == 0, unit_delta(boundary, design, 0),
                         unit_delta(boundary, design, 1))
    jumps = at_boundary * (delta_old - delta_new)[:, np.newaxis]  # (boundaries, K)
    # sample k has passed every boundary whose fractional position is below k
    passed = np.searchsorted(position, np.arange(alpha.shape[0]), side="right")
    cumulative = np.vstack([np.zeros((1, weights.shape[1])), np.cumsum(jumps, axis=0)])
    regressors += cumulative[passed]
    return regressors


class KnotNormalEquations:
    """Streaming normal equations of per-knot parameters.

    Column order: for each knot, its families' coefficients in family order (periodic
    families, then the slope), then one shared constant when ``constant``.

    Parameters
    ----------
    families : the applied families of one knot (no ``ConstantBasis``).
    knot_count : K, the knots fitted.
    constant : add the shared position-offset column.
    """

    def __init__(
        self, families: Sequence[BasisFamily], knot_count: int, constant: bool
    ) -> None:
        if knot_count < 1:
            raise MalformedTrial("no knot to fit")
        self.families = tuple(families)
        self.knot_count = int(knot_count)
        self.constant = bool(constant)
        self.per_knot = sum(f.size for f in self.families)
        self.size = self.knot_count * self.per_knot + (1 if self.constant else 0)
        self._fourier = next((f for f in self.families if isinstance(f, FourierBasis)), None)
        self._slope = any(isinstance(f, SlopeBasis) for f in self.families)
        others = [
            f for f in self.families if not isinstance(f, FourierBasis | SlopeBasis)
        ]
        self._explicit = self._fourier is None or bool(others)
        self.sample_count = 0
        self._sum_e2 = 0.0
        if self._explicit:
            self._gram = np.zeros((self.size, self.size))
            self._rhs = np.zeros(self.size)
            return
        assert self._fourier is not None
        k = self.knot_count
        self._dense_count = (k if self._slope else 0) + (1 if self.constant else 0)
        self._pairs = [(j, j) for j in range(k)] + [(j, j + 1) for j in range(k - 1)]
        # rows: pairs (w_j w_j'), errors (w_j e), cross (w_j d_c) for every dense column c
        rows = len(self._pairs) + k + k * self._dense_count
        self._sums = ExponentialSums(2 * self._fourier.harmonics, rows)
        self._dense_gram = np.zeros((self._dense_count, self._dense_count))
        self._dense_rhs = np.zeros(self._dense_count)

    def _dense_columns(self, weights: FloatArray, regressors: FloatArray | None) -> FloatArray:
        parts = []
        if self._slope:
            assert regressors is not None
            parts.append(regressors)
        if self.constant:
            parts.append(np.ones((weights.shape[0], 1)))
        return np.concatenate(parts, axis=1) if parts else np.zeros((weights.shape[0], 0))

    def _explicit_phi(
        self, alpha: FloatArray, weights: FloatArray, regressors: FloatArray | None
    ) -> FloatArray:
        blocks: list[FloatArray] = []
        periodic = [f.evaluate(alpha) for f in self.families if not isinstance(f, SlopeBasis)]
        for j in range(self.knot_count):
            blocks.extend(weights[:, j : j + 1] * values for values in periodic)
            if self._slope:
                assert regressors is not None
                blocks.append(regressors[:, j : j + 1])
        if self.constant:
            blocks.append(np.ones((alpha.shape[0], 1)))
        return np.concatenate(blocks, axis=1)

    def add(
        self,
        alpha: FloatArray,
        error: FloatArray,
        weights: FloatArray,
        regressors: FloatArray | None,
    ) -> None:
        """Accumulate samples: α (N,), e (N,), knot weights (N, K), slope regressors (N, K)."""
        if weights.shape != (alpha.shape[0], self.knot_count):
            raise MalformedTrial(f"weights must be (N, {self.knot_count}), got {weights.shape}")
        if self._slope and (regressors is None or regressors.shape != weights.shape):
            raise MalformedTrial("slope regressors must be given with the weights' shape")
        for start in range(0, alpha.shape[0], DEFAULT_CHUNK):
            chunk = slice(start, start + DEFAULT_CHUNK)
            self._add_chunk(
                alpha[chunk], error[chunk], weights[chunk],
                None if regressors is None else regressors[chunk],
            )

    def _add_chunk(
        self, a: FloatArray, e: FloatArray, w: FloatArray, r: FloatArray | None
    ) -> None:
        if a.shape[0] == 0:
            return
        self.sample_count += a.shape[0]
        self._sum_e2 += float(e @ e)
        if self._explicit:
            phi = self._explicit_phi(a, w, r)
            self._gram += phi.T @ phi
            self._rhs += phi.T @ e
            return
        dense = self._dense_columns(w, r)
        self._dense_gram += dense.T @ dense
        self._dense_rhs += dense.T @ e
        rows = [w[:, j] * w[:, jj] for j, jj in self._pairs]
        rows += [w[:, j] * e for j in range(self.knot_count)]
        rows += [
            w[:, j] * dense[:, c] for j in range(self.knot_count) for c in range(dense.shape[1])
        ]
        self._sums.add(np.mod(a, TWO_PI), np.array(rows))

    def system(self) -> tuple[FloatArray, FloatArray]:
        """(G, r) in column order."""
        if self._explicit:
            return self._gram.copy(), self._rhs.copy()
        assert self._fourier is not None
        harmonics = self._fourier.harmonics
        f_size = 2 * harmonics
        per = self.per_knot
        gram = np.zeros((self.size, self.size))
        rhs = np.zeros(self.size)
        sums = self._sums.sums()
        k = self.knot_count

        def fourier(j: int) -> slice:
            return slice(j * per, j * per + f_size)

        dense_index = []
        for j in range(k):
            if self._slope:
                dense_index.append(j * per + f_size)
        if self.constant:
            dense_index.append(self.size - 1)
        dense = np.asarray(dense_index, dtype=np.int64)
        for row, (j, jj) in enumerate(self._pairs):
            block = fourier_gram_block(sums[row], harmonics)
            gram[fourier(j), fourier(jj)] = block
            gram[fourier(jj), fourier(j)] = block.T
        base = len(self._pairs)
        for j in range(k):
            rhs[fourier(j)] = fourier_projection(sums[base + j], harmonics)
        base += k
        for j in range(k):
            for c in range(self._dense_count):
                cross = fourier_projection(sums[base + j * self._dense_count + c], harmonics)
                gram[fourier(j), dense[c]] = cross
                gram[dense[c], fourier(j)] = cross
        gram[np.ix_(dense, dense)] = self._dense_gram
        rhs[dense] = self._dense_rhs
        return gram, rhs

    @property
    def sum_squared_error(self) -> float:
        """Σ e² of the samples added so far [m²]."""
        return self._sum_e2
