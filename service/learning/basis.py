"""Basis families: the functions of α on which errors and corrections are parameterised.

A learning set-up is a list of families; the parameter vector θ is their coefficients
concatenated in list order. Periodic families are added to both shear waveforms as they
are; non-periodic ones go in through their δ functions (:mod:`service.learning.delta`);
families with ``applied = False`` (the constant) are estimated but never applied.
"""

from __future__ import annotations

import math
from abc import ABC, abstractmethod
from collections.abc import Sequence

import numpy as np
import numpy.typing as npt

from piezo_ilc.service.learning.delta import delta_functions
from piezo_ilc.service.learning.design import TWO_PI, WaveformDesign
from piezo_ilc.service.learning.errors import ConfigurationError

FloatArray = npt.NDArray[np.float64]

RBF_NEGLIGIBLE = 1e-18  # RBF values below this (relative to the peak 1) are left out of Φ


class BasisFamily(ABC):
    """One family of basis functions φ_i(α), i = 1…size."""

    #: periodic with period 2π (added to both shears as is)
    periodic: bool = True
    #: contributes to the waveforms (False: estimated only)
    applied: bool = True

    @property
    @abstractmethod
    def size(self) -> int:
        """Number of basis functions m of the family."""

    @property
    @abstractmethod
    def names(self) -> tuple[str, ...]:
        """One name per basis function, in parameter order."""

    @property
    @abstractmethod
    def description(self) -> str:
        """Compact identifier, e.g. ``fourier(100)``; stored with a learning state."""

    @abstractmethod
    def evaluate(self, alpha: FloatArray) -> FloatArray:
        """Φ: shape (N, size) for angles ``alpha`` [rad] of shape (N,)."""

    def waveform_terms(self, alpha: FloatArray, design: WaveformDesign) -> FloatArray:
        """Per-group waveform contribution of each basis function, shape (2, N, size).

        Periodic families add φ itself to both shears; non-periodic ones override this.
        """
        phi = self.evaluate(alpha)
        return np.stack([phi, phi])


class FourierBasis(BasisFamily):
    """cos(iα) for i = 1…M, then sin(iα) for i = 1…M (evaluated on α wrapped to [0, 2π))."""

    def __init__(self, harmonics: int) -> None:
        if not isinstance(harmonics, int) or harmonics < 1:
            raise ConfigurationError(f"FourierBasis needs harmonics >= 1, got {harmonics!r}")
        self.harmonics = harmonics

    @property
    def size(self) -> int:
        return 2 * self.harmonics

    @property
    def names(self) -> tuple[str, ...]:
        m = range(1, self.harmonics + 1)
        return tuple(f"cos{i}" for i in m) + tuple(f"sin{i}" for i in m)

    @property
    def description(self) -> str:
        return f"fourier({self.harmonics})"

    def evaluate(self, alpha: FloatArray) -> FloatArray:
        # Wrapping first keeps i·α small, so high harmonics of a long trial stay accurate.
        wrapped = np.mod(np.asarray(alpha, dtype=np.float64), TWO_PI)
        angles = np.multiply.outer(wrapped, np.arange(1, self.harmonics + 1, dtype=np.float64))
        return np.concatenate([np.cos(angles), np.sin(angles)], axis=1)


class SlopeBasis(BasisFamily):
    """The non-periodic φ(α) = α: a slope mismatch between mover and reference."""

    periodic = False

    @property
    def size(self) -> int:
        return 1

    @property
    def names(self) -> tuple[str, ...]:
        return ("slope",)

    @property
    def description(self) -> str:
        return "slope"

    def evaluate(self, alpha: FloatArray) -> FloatArray:
        return np.asarray(alpha, dtype=np.float64).reshape(-1, 1)

    def waveform_terms(self, alpha: FloatArray, design: WaveformDesign) -> FloatArray:
        return delta_functions(alpha, design)[:, :, np.newaxis]


class ConstantBasis(BasisFamily):
    """φ(α) = 1: a position offset, estimated so it does not leak into other terms,
    never applied to the waveforms."""

    periodic = True
    applied = False

    @property
    def size(self) -> int:
        return 1

    @property
    def names(self) -> tuple[str, ...]:
        return ("constant",)

    @property
    def description(self) -> str:
        return "constant"

    def evaluate(self, alpha: FloatArray) -> FloatArray:
        return np.ones((np.asarray(alpha).shape[0], 1), dtype=np.float64)

    def waveform_terms(self, alpha: FloatArray, design: WaveformDesign) -> FloatArray:
        return np.zeros((2, np.asarray(alpha).shape[0], 1), dtype=np.float64)


class PeriodicRBFBasis(BasisFamily):
    r"""Periodic radial basis functions (von Mises bumps) at equidistant centres.

    :math:`\phi_j(\alpha) = \exp\big((\cos(\alpha - c_j) - 1) / w^2\big)`,
    :math:`c_j = 2\pi j / n`, which is a Gaussian of standard deviation w near its centre.
    """

    def __init__(self, count: int, width: float) -> None:
        if not isinstance(count, int) or count < 1:
            raise ConfigurationError(f"PeriodicRBFBasis needs count >= 1, got {count!r}")
        if not (math.isfinite(width) and width > 0.0):
            raise ConfigurationError(f"PeriodicRBFBasis needs a finite width > 0, got {width!r}")
        self.count = count
        self.width = float(width)

    @property
    def centres(self) -> FloatArray:
        """Centre angles c_j [rad]."""
        return TWO_PI * np.arange(self.count, dtype=np.float64) / self.count

    @property
    def size(self) -> int:
        return self.count

    @property
    def names(self) -> tuple[str, ...]:
        return tuple(f"rbf{j}" for j in range(self.count))

    @property
    def description(self) -> str:
        return f"rbf({self.count},{self.width!r})"

    def evaluate(self, alpha: FloatArray) -> FloatArray:
        a = np.asarray(alpha, dtype=np.float64)
        return np.exp((np.cos(np.subtract.outer(a, self.centres)) - 1.0) / self.width**2)

    @property
    def band_half_width(self) -> int:
        """K: beyond K centre spacings from α every φ_j is below ``RBF_NEGLIGIBLE``."""
        threshold = 1.0 + self.width**2 * math.log(RBF_NEGLIGIBLE)  # cos(x) at the cut-off
        if threshold <= -1.0:
            return self.count  # wide bumps: never negligible
        spacing = TWO_PI / self.count
        return min(self.count, math.ceil(math.acos(threshold) / spacing) + 1)

    @property
    def banded(self) -> bool:
        """True when the band 2K+1 is narrower than the family (no centre counted twice)."""
        return 2 * self.band_half_width + 1 <= self.count

    def band(self, alpha: FloatArray) -> tuple[npt.NDArray[np.int64], FloatArray]:
        """Non-negligible entries of Φ: centre indices (N, 2K+1) and values (N, 2K+1)."""
        a = np.asarray(alpha, dtype=np.float64)
        k = self.band_half_width
        nearest = np.rint(np.mod(a, TWO_PI) * (self.count / TWO_PI)).astype(np.int64)
        columns = np.mod(nearest[:, np.newaxis] + np.arange(-k, k + 1), self.count)
        values = np.exp((np.cos(a[:, np.newaxis] - self.centres[columns]) - 1.0) / self.width**2)
        return columns, values


def total_size(families: Sequence[BasisFamily]) -> int:
    """Number of parameters of a list of families."""
    return sum(f.size for f in families)


def parameter_names(families: Sequence[BasisFamily]) -> tuple[str, ...]:
    """Parameter names of a list of families, in θ order."""
    return tuple(name for f in families for name in f.names)
