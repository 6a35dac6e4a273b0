"""Learning parameters as a pydantic model: TOML-friendly names, validated, unknown keys refused.

The daemon's configuration embeds one ``LearningSettings`` per actuator; the CLI reads it
from the ``[learning]`` table of a TOML file (:func:`load_learning_settings`).
"""

from __future__ import annotations

from pathlib import Path
from typing import Any, Self

from pydantic import BaseModel, ConfigDict, Field, ValidationError, model_validator

from piezo_ilc.service.config_files import (
    SettingsFileError,
    describe_validation_error,
    read_toml,
)
from piezo_ilc.service.learning import (
    DEFAULT_GAIN_RATIO,
    LearningConfig,
    LearningError,
    WaveformDesign,
)


class LearningSettings(BaseModel):
    """Parameters of the α-domain learning (SI units, see docs/learning.md)."""

    model_config = ConfigDict(extra="forbid", frozen=True)

    step_size: float = Field(3e-7, gt=0.0, description="kappa [m/rad]")
    shear_gain: float = Field(3e-9, gt=0.0, description="c_hat [m/V]")
    voltage_max: float = Field(250.0, gt=0.0, description="symmetric voltage range [V]")
    contact_threshold: float = Field(0.0, description="clamp voltage at/above = contact [V]")
    clamp_clamped: float = Field(200.0, description="clamp level in contact [V]")
    clamp_lifted: float = Field(-200.0, description="clamp level lifted [V]")
    takeover_fraction: float = Field(0.05, gt=0.0, lt=0.25)
    clamp_transition_fraction: float = Field(0.04, gt=0.0)
    shear_guard_fraction: float = Field(0.01, gt=0.0)
    table_length: int = Field(1024, ge=256, le=4096, description="power of two")
    learning_gain: float | None = Field(
        None, gt=0.0, description="gamma [V/m]; default gain_ratio / shear_gain"
    )
    gain_ratio: float = Field(
        DEFAULT_GAIN_RATIO, gt=0.0, lt=2.0, description="gamma·c_hat when learning_gain unset"
    )
    harmonics: int = Field(100, ge=0, description="Fourier harmonics M (0 = none)")
    rbf_count: int = Field(0, ge=0, description="periodic RBFs (0 = none)")
    rbf_width: float = Field(0.0, ge=0.0, description="RBF width [rad]; 0 = half spacing")
    slope: bool = True
    constant: bool = True
    # Range, NaN and length are checked by LearningConfig (via _builds_a_config), which
    # names the offending harmonic; a pydantic constraint here would not know the length.
    forgetting: float | tuple[float, ...] = Field(
        1.0,
        description="q in theta <- Q·(theta + gamma·theta_e): one q in (0, 1] for every "
        "parameter, or a list with one q per Fourier harmonic",
    )
    forgetting_cutoff_harmonic: int | None = Field(
        None,
        ge=1,
        description="with a single q: harmonic i > i_c gets q·(i_c/i)^2 (low-pass roll-off)",
    )

    @model_validator(mode="after")
    def _builds_a_config(self) -> Self:
        # Cross-field rules (0 < γĉ < 2, phases fit, table length a power of two) live in
        # the learning core; run them here so a bad file fails at load time.
        self.to_learning_config()
        return self

    @property
    def effective_learning_gain(self) -> float:
        """γ [V/m]: ``learning_gain`` or ``gain_ratio / shear_gain``."""
        if self.learning_gain is not None:
            return self.learning_gain
        return self.gain_ratio / self.shear_gain

    def to_learning_config(self) -> LearningConfig:
        """The validated core configuration (raises a LearningError subclass)."""
        design = WaveformDesign(
            step_size=self.step_size,
            shear_gain=self.shear_gain,
            voltage_max=self.voltage_max,
            contact_threshold=self.contact_threshold,
            clamp_clamped=self.clamp_clamped,
            clamp_lifted=self.clamp_lifted,
            takeover_fraction=self.takeover_fraction,
            clamp_transition_fraction=self.clamp_transition_fraction,
            shear_guard_fraction=self.shear_guard_fraction,
        )
        return LearningConfig(
            design=design,
            table_length=self.table_length,
            learning_gain=self.effective_learning_gain,
            harmonics=self.harmonics,
            rbf_count=self.rbf_count,
            rbf_width=self.rbf_width,
            slope=self.slope,
            constant=self.constant,
            forgetting=self.forgetting,
            forgetting_cutoff_harmonic=self.forgetting_cutoff_harmonic,
        )

    def to_config(self) -> LearningConfig:
        """Alias of :meth:`to_learning_config`."""
        return self.to_learning_config()


def learning_settings(data: dict[str, Any], source: str = "settings") -> LearningSettings:
    """Validate a mapping; SettingsFileError with ``key: message`` lines on failure."""
    try:
        return LearningSettings.model_validate(data)
    except ValidationError as exc:
        raise SettingsFileError(
            f"{source}: {'; '.join(describe_validation_error(exc, 'learning'))}"
        ) from exc
    except LearningError as exc:  # pragma: no cover - pydantic wraps it, kept for safety
        raise SettingsFileError(f"{source}: {exc}") from exc


def load_learning_settings(
    path: Path | None, overrides: dict[str, Any] | None = None
) -> LearningSettings:
    """Settings from the ``[learning]`` table of a TOML file (defaults when ``path`` is
    None), with ``overrides`` (e.g. from the command line) applied on top."""
    data: dict[str, Any] = {}
    source = "defaults"
    if path is not None:
        source = str(path)
        document = read_toml(path, "learning settings")
        unknown = sorted(set(document) - {"learning"})
        if unknown:
            raise SettingsFileError(
                f"{path}: unknown top-level keys {unknown} (expected [learning])"
            )
        table = document.get("learning", {})
        if not isinstance(table, dict):
            raise SettingsFileError(f"{path}: 'learning' must be a table")
        data.update(table)
    data.update({k: v for k, v in (overrides or {}).items() if v is not None})
    return learning_settings(data, source)
