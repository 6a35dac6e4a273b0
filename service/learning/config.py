"""Learning configuration: waveform design, basis families, gain and forgetting."""

from __future__ import annotations

import math
from dataclasses import dataclass, field

from service.learning.basis import (
    BasisFamily,
    ConstantBasis,
    FourierBasis,
    PeriodicRBFBasis,
    SlopeBasis,
)
from service.learning.design import DEFAULT_SHEAR_GAIN, TWO_PI, WaveformDesign
from service.learning.errors import ConfigurationError, DesignError
from service.learning.tables import check_table_length

DEFAULT_GAIN_RATIO = 0.5  # γ·ĉ: halves the error per trial and still converges for c < 4ĉ


@dataclass(frozen=True)
class LearningConfig:
    """Everything the learner needs, validated on construction.

    ``learning_gain`` is γ [V/m]; the theorem needs 0 < γ·ĉ < 2 (γ = 1/ĉ converges in one
    trial when the true c equals ĉ). The default, 0.5/ĉ for the default ĉ, leaves margin
    for a real c up to 4ĉ; set it explicitly when changing ``design.shear_gain``.
    ``rbf_width`` 0 means half the centre spacing (2π / rbf_count / 2). ``forgetting`` q
    scales the learned parameters each trial (θ ← q·θ + γ·θ_e; q = 1: none).
    """

    design: WaveformDesign = field(default_factory=WaveformDesign)
    table_length: int = 1024
    learning_gain: float = DEFAULT_GAIN_RATIO / DEFAULT_SHEAR_GAIN
    harmonics: int = 100
    rbf_count: int = 0
    rbf_width: float = 0.0
    slope: bool = True
    constant: bool = True
    forgetting: float = 1.0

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
        if not (math.isfinite(self.rbf_width) and self.rbf_width >= 0.0):
            raise ConfigurationError(f"rbf_width must be finite and >= 0, got {self.rbf_width}")
        if not (math.isfinite(self.forgetting) and 0.0 < self.forgetting <= 1.0):
            raise ConfigurationError(f"forgetting must be in (0, 1], got {self.forgetting}")
        if self.harmonics == 0 and self.rbf_count == 0 and not self.slope:
            raise ConfigurationError("no applied basis family: set harmonics, rbf_count or slope")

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
