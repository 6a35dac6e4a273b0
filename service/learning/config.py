"""Learning configuration: waveform design, basis families, gain and forgetting."""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass, field

import numpy as np
import numpy.typing as npt

from piezo_ilc.service.learning.basis import (
    BasisFamily,
    ConstantBasis,
    FourierBasis,
    PeriodicRBFBasis,
    SlopeBasis,
)
from piezo_ilc.service.learning.design import DEFAULT_SHEAR_GAIN, TWO_PI, WaveformDesign
from piezo_ilc.service.learning.errors import ConfigurationError, DesignError
from piezo_ilc.service.learning.tables import check_table_length

DEFAULT_GAIN_RATIO = 1.0  # γ·ĉ: the paper's one-trial gain; converges for a true c < 2ĉ
# An update may add at most this much RMS position noise per unit of measurement noise
# (next RMS(e_td) ≈ σ·√(1 + g²): +4.4 % at 0.3); above, the update is shrunk by a ridge.
DEFAULT_NOISE_GAIN_LIMIT = 0.3
# Below this many samples per fitted parameter a trial is refused: even a well-spread
# least-squares fit then has noise gain γĉ·√(m/N) > 0.5 at the default γĉ = 1.
DEFAULT_MIN_SAMPLES_PER_PARAMETER = 4.0
MAX_NOISE_GAIN_LIMIT = 10.0

FloatArray = npt.NDArray[np.float64]


def rolloff_forgetting(q: float, cutoff_harmonic: int, harmonics: int) -> FloatArray:
    r"""Per-harmonic forgetting of a low-pass robustness (Q) filter with a flat passband.

    Parameters
    ----------
    q : float
        Passband factor, 0 < q <= 1 (1: no forgetting up to the cut-off).
    cutoff_harmonic : int
        Last harmonic i_c >= 1 that gets the full ``q``.
    harmonics : int
        Number of Fourier harmonics M >= 0.

    Returns
    -------
    numpy.ndarray
        Shape (M,): q_i for i = 1 … M,

        .. math:: q_i = q \cdot \min\bigl(1, (i_c / i)^2\bigr),

        i.e. exactly q up to the cut-off, then the -40 dB/decade roll-off of a
        second-order low-pass (q_i = q/4 at 2·i_c, q/100 at 10·i_c). Monotone
        non-increasing in i and strictly positive.

    Notes
    -----
    The Q filter of ILC practice (Bristow, Tharayil & Alleyne, IEEE Control Systems 26(3),
    2006) is a zero-phase low-pass: it lets learning act where the plant model ĉ is
    trusted and damps it above, where model error, noise and trial-varying disturbances
    would otherwise be integrated trial after trial. On a Fourier basis a zero-phase filter
    is simply a real factor per harmonic, so the same harmonic scales cos iα and sin iα.
    The ratio is squared by multiplication, not ``**``, so the profile is bit-identical
    on every platform (it is recorded with, and compared against, every learning state).
    """
    if isinstance(cutoff_harmonic, bool) or not isinstance(cutoff_harmonic, int):
        raise ConfigurationError(
            f"forgetting_cutoff_harmonic must be an integer >= 1, got {cutoff_harmonic!r}"
        )
    if cutoff_harmonic < 1:
        raise ConfigurationError(
            f"forgetting_cutoff_harmonic must be >= 1 (harmonic 1 is the lowest), "
            f"got {cutoff_harmonic}"
        )
    i = np.arange(1, harmonics + 1, dtype=np.float64)
    ratio = np.minimum(1.0, float(cutoff_harmonic) / i)
    profile: FloatArray = q * (ratio * ratio)
    return profile


def _check_factor(value: object, what: str) -> float:
    """A forgetting factor as a float, or ConfigurationError naming ``what`` is wrong."""
    if isinstance(value, bool) or not isinstance(value, int | float | np.floating | np.integer):
        raise ConfigurationError(f"{what} must be a number in (0, 1], got {value!r}")
    factor = float(value)
    if math.isnan(factor):
        raise ConfigurationError(f"{what} is NaN; it must be a number in (0, 1]")
    if not 0.0 < factor <= 1.0:
        raise ConfigurationError(f"{what} must be in (0, 1], got {factor!r}")
    return factor


@dataclass(frozen=True)
class LearningConfig:
    """Everything the learner needs, validated on construction.

    ``learning_gain`` is γ [V/m]; the theorem needs 0 < γ·ĉ < 2 (γ = 1/ĉ converges in one
    trial when the true c equals ĉ). The default, 1/ĉ for the default ĉ, converges for a
    real c up to 2ĉ; set it explicitly when changing ``design.shear_gain``.
    ``rbf_width`` 0 means half the centre spacing (2π / rbf_count / 2).

    ``forgetting`` is the robustness (Q) filter of the update θ_u ← Q·(θ_u + γ·θ_e), Q
    diagonal (:meth:`forgetting_factors`; 1 everywhere: no filter):

    - a float q in (0, 1]: every accumulated parameter gets q; with
      ``forgetting_cutoff_harmonic`` i_c, harmonic i gets q·min(1, (i_c/i)²) instead
      (:func:`rolloff_forgetting`) while RBF and slope parameters keep q;
    - a sequence of ``harmonics`` factors q_1 … q_M in (0, 1]: cos iα and sin iα get q_i,
      the RBF and slope parameters are not filtered (1.0): the list describes the
      harmonics only, and a slope is the zero-frequency end of a low-pass.

    With Q outside the sum a harmonic contracts by q_i·(1 − γc) per trial, so the bound
    0 < γc < 2 suffices for every 0 < q_i <= 1; a filtered harmonic settles at
    q_iγc / (1 − q_i + q_iγc) of the full correction (docs/learning.md). A sequence is
    stored as a tuple of floats (the config stays hashable and comparable).
    """

    design: WaveformDesign = field(default_factory=WaveformDesign)
    table_length: int = 1024
    learning_gain: float = DEFAULT_GAIN_RATIO / DEFAULT_SHEAR_GAIN
    harmonics: int = 100
    rbf_count: int = 0
    rbf_width: float = 0.0
    slope: bool = True
    constant: bool = True
    forgetting: float | Sequence[float] = 1.0
    forgetting_cutoff_harmonic: int | None = None
    noise_gain_limit: float = DEFAULT_NOISE_GAIN_LIMIT
    min_samples_per_parameter: float = DEFAULT_MIN_SAMPLES_PER_PARAMETER

    def __post_init__(self) -> None:
        if not isinstance(self.design, WaveformDesign):
            raise ConfigurationError(f"design must be a WaveformDesign, got {type(self.design)}")
        try:
            check_table_length(self.table_length)
        except DesignError as exc:
            raise ConfigurationError(str(exc)) from exc
        gamma_c = self.learning_gain * self.design.shear_gain
        if not (math.isfinite(gamma_c) and 0.0 < gamma_c < 2.0):
            raise ConfigurationError(
                f"learning gain γ = {self.learning_gain:.6g} V/m gives γ·ĉ = {gamma_c:.4g}; "
                "the update converges only for 0 < γ·ĉ < 2 (it diverges outside)"
            )
        for name in ("harmonics", "rbf_count"):
            value = getattr(self, name)
            if not isinstance(value, int) or isinstance(value, bool) or value < 0:
                raise ConfigurationError(f"{name} must be an integer >= 0, got {value!r}")
        if 4 * self.harmonics > self.table_length:
            raise ConfigurationError(
                f"{self.harmonics} harmonics need a table of at least {4 * self.harmonics} "
                f"entries to be represented (got {self.table_length})"
            )
        if self.rbf_count > self.table_length:
            raise ConfigurationError(
                f"{self.rbf_count} radial basis functions are more than the table's "
                f"{self.table_length} entries can represent"
            )
        if not (
            isinstance(self.noise_gain_limit, int | float)
            and math.isfinite(self.noise_gain_limit)
            and 0.0 < self.noise_gain_limit <= MAX_NOISE_GAIN_LIMIT
        ):
            raise ConfigurationError(
                f"noise_gain_limit must be in (0, {MAX_NOISE_GAIN_LIMIT:g}], got "
                f"{self.noise_gain_limit!r}"
            )
        if not (
            isinstance(self.min_samples_per_parameter, int | float)
            and math.isfinite(self.min_samples_per_parameter)
            and self.min_samples_per_parameter >= 1.0
        ):
            raise ConfigurationError(
                "min_samples_per_parameter must be a number >= 1, got "
                f"{self.min_samples_per_parameter!r}"
            )
        if not (math.isfinite(self.rbf_width) and self.rbf_width >= 0.0):
            raise ConfigurationError(f"rbf_width must be finite and >= 0, got {self.rbf_width}")
        self._check_forgetting()
        if self.harmonics == 0 and self.rbf_count == 0 and not self.slope:
            raise ConfigurationError("no applied basis family: set harmonics, rbf_count or slope")

    def _check_forgetting(self) -> None:
        forgetting = self.forgetting
        if isinstance(forgetting, str | bytes) or not isinstance(
            forgetting, Sequence | np.ndarray | int | float | np.floating | np.integer
        ):
            raise ConfigurationError(
                "forgetting must be a number in (0, 1] or a sequence of one per harmonic, "
                f"got {forgetting!r}"
            )
        if isinstance(forgetting, Sequence | np.ndarray):
            if isinstance(forgetting, np.ndarray) and forgetting.ndim != 1:
                raise ConfigurationError(
                    f"forgetting as a sequence must be 1-D, got shape {forgetting.shape}"
                )
            values = list(forgetting)
            if len(values) != self.harmonics:
                raise ConfigurationError(
                    f"forgetting has {len(values)} factors but there are {self.harmonics} "
                    "harmonics: give exactly one per harmonic (or a single number)"
                )
            factors = tuple(
                _check_factor(v, f"forgetting[{k}] (harmonic {k + 1})")
                for k, v in enumerate(values)
            )
            if self.forgetting_cutoff_harmonic is not None:
                raise ConfigurationError(
                    "forgetting_cutoff_harmonic needs a single forgetting factor; with one "
                    "factor per harmonic the roll-off is already in the list"
                )
            object.__setattr__(self, "forgetting", factors)
            return
        object.__setattr__(self, "forgetting", _check_factor(forgetting, "forgetting"))
        if self.forgetting_cutoff_harmonic is not None:
            if self.harmonics == 0:
                raise ConfigurationError(
                    "forgetting_cutoff_harmonic is set but there are no Fourier harmonics"
                )
            rolloff_forgetting(1.0, self.forgetting_cutoff_harmonic, 0)  # validates i_c

    @property
    def harmonic_forgetting(self) -> FloatArray:
        """q_i for harmonics i = 1 … M, shape (M,), from whichever form is configured."""
        if isinstance(self.forgetting, Sequence):  # a tuple after __post_init__
            return np.array(self.forgetting, dtype=np.float64)
        q = self.forgetting
        if self.forgetting_cutoff_harmonic is None:
            return np.full(self.harmonics, q)
        return rolloff_forgetting(q, self.forgetting_cutoff_harmonic, self.harmonics)

    @property
    def other_forgetting(self) -> float:
        """The factor of the RBF and slope parameters: scalar ``forgetting``, else 1."""
        return 1.0 if isinstance(self.forgetting, Sequence) else self.forgetting

    def forgetting_factors(self) -> FloatArray:
        """Diagonal of Q in θ order (:meth:`basis_families`), shape (m,).

        Fourier: the harmonic profile twice (cos 1…M, then sin 1…M); RBF and slope:
        :attr:`other_forgetting`; the constant: 1, because it is not accumulated (it
        holds each trial's estimate), so the entry only keeps the vector aligned with θ.
        """
        parts: list[FloatArray] = []
        for family in self.basis_families():
            if isinstance(family, FourierBasis):
                profile = self.harmonic_forgetting
                parts.append(np.concatenate([profile, profile]))
            elif isinstance(family, ConstantBasis):
                parts.append(np.ones(family.size))
            else:
                parts.append(np.full(family.size, self.other_forgetting))
        factors: FloatArray = np.concatenate(parts) if parts else np.zeros(0)
        return factors

    @property
    def gain_ratio(self) -> float:
        """γ·ĉ, dimensionless (1 = one-trial convergence for c = ĉ)."""
        return self.learning_gain * self.design.shear_gain

    @property
    def effective_rbf_width(self) -> float:
        """RBF width [rad]: ``rbf_width`` or, when 0, half the centre spacing."""
        if self.rbf_width > 0.0 or self.rbf_count == 0:
            return self.rbf_width
        return 0.5 * TWO_PI / self.rbf_count

    def basis_families(self) -> list[BasisFamily]:
        """The families in θ order: Fourier, RBF, slope, constant (those enabled)."""
        families: list[BasisFamily] = []
        if self.harmonics > 0:
            families.append(FourierBasis(self.harmonics))
        if self.rbf_count > 0:
            families.append(PeriodicRBFBasis(self.rbf_count, self.effective_rbf_width))
        if self.slope:
            families.append(SlopeBasis())
        if self.constant:
            families.append(ConstantBasis())
        return families
