"""Learning parameters as a pydantic model: TOML-friendly names, validated, unknown keys refused.

The daemon's configuration embeds one ``LearningSettings`` per actuator; the CLI reads it
from the ``[learning]`` table of a TOML file, or from an actuator's ``[actuators.learning]``
table of a daemon configuration (:func:`load_learning_settings`).
"""

from __future__ import annotations

from pathlib import Path
from typing import Any, Self

from pydantic import BaseModel, ConfigDict, Field, ValidationError, field_validator, model_validator

from piezo_ilc.service.config_files import (
    SettingsFileError,
    describe_validation_error,
    read_toml,
)
from piezo_ilc.service.learning import (
    DEFAULT_GAIN_RATIO,
    DEFAULT_MIN_SAMPLES_PER_PARAMETER,
    DEFAULT_NOISE_GAIN_LIMIT,
    LearningConfig,
    LearningError,
    RateAwareConfig,
    WaveformDesign,
)
from piezo_ilc.service.learning.rate_model import (
    DEFAULT_KNOT_SPACING,
    DEFAULT_KNOT_TOLERANCE,
    DEFAULT_MAX_KNOTS,
    MAX_KNOTS_LIMIT,
)

MAX_HARMONICS = 1024  # a 4096-entry table represents at most 1024 harmonics
MAX_RBF_COUNT = 4096  # no more RBFs than the longest table has entries


class LearningSettings(BaseModel):
    """Parameters of the α-domain learning (SI units, see docs/learning.md).

    Strict types: a boolean is not a number and a number is not a boolean.
    """

    model_config = ConfigDict(extra="forbid", frozen=True, strict=True)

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
    harmonics: int = Field(
        100, ge=0, le=MAX_HARMONICS, description="Fourier harmonics M (0 = none)"
    )
    rbf_count: int = Field(0, ge=0, le=MAX_RBF_COUNT, description="periodic RBFs (0 = none)")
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
    noise_gain_limit: float = Field(
        DEFAULT_NOISE_GAIN_LIMIT,
        gt=0.0,
        le=10.0,
        description="most RMS position noise an update may add per unit of measurement "
        "noise; a larger update is shrunk by a ridge",
    )
    min_samples_per_parameter: float = Field(
        DEFAULT_MIN_SAMPLES_PER_PARAMETER,
        ge=1.0,
        le=1000.0,
        description="fewer samples per fitted parameter and a knot is not updated",
    )
    knot_tolerance: float = Field(
        DEFAULT_KNOT_TOLERANCE,
        gt=0.0,
        le=0.25,
        description="step frequencies within this relative distance share a knot",
    )
    knot_spacing: float = Field(
        DEFAULT_KNOT_SPACING,
        gt=1.0,
        le=100.0,
        description="a ramp trial places knots at most this frequency ratio apart",
    )
    max_knots: int = Field(
        DEFAULT_MAX_KNOTS, ge=1, le=MAX_KNOTS_LIMIT, description="knots per walking direction"
    )
    mirror_direction: bool = Field(
        True,
        description="a direction without knots runs the other direction's knots (else the "
        "nominal tables)",
    )

    @field_validator("forgetting", mode="before")
    @classmethod
    def _forgetting_list(cls, value: object) -> object:
        # TOML gives a list; a boolean is not a factor (strict mode refuses it as a float,
        # but not inside a list that pydantic would coerce)
        if isinstance(value, list):
            if any(isinstance(v, bool) for v in value):
                raise ValueError("forgetting factors must be numbers, not true/false")
            return tuple(value)
        return value

    @model_validator(mode="after")
    def _builds_a_config(self) -> Self:
        # Cross-field rules (0 < γĉ < 2, phases fit, table length a power of two, knot
        # spacing against the tolerance) live in the learning core; run them here so a bad
        # file fails at load time.
        self.to_rate_aware_config()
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
            noise_gain_limit=self.noise_gain_limit,
            min_samples_per_parameter=self.min_samples_per_parameter,
        )

    def to_config(self) -> LearningConfig:
        """Alias of :meth:`to_learning_config`."""
        return self.to_learning_config()

    def to_rate_aware_config(self) -> RateAwareConfig:
        """The validated configuration of the rate-aware learner (``RateAwareLearner``)."""
        return RateAwareConfig(
            learning=self.to_learning_config(),
            knot_tolerance=self.knot_tolerance,
            knot_spacing=self.knot_spacing,
            max_knots=self.max_knots,
            mirror_direction=self.mirror_direction,
        )


def _plain(line: str) -> str:
    """A validation line without pydantic's "Value error, " prefix."""
    return line.replace("Value error, ", "")


def learning_settings(data: dict[str, Any], source: str = "settings") -> LearningSettings:
    """Validate a mapping; SettingsFileError with ``key: message`` lines on failure, after
    ``source: `` unless ``source`` is empty."""
    try:
        return LearningSettings.model_validate(data)
    except ValidationError as exc:
        lines = "; ".join(_plain(line) for line in describe_validation_error(exc, "learning"))
        raise SettingsFileError(f"{source}: {lines}" if source else lines) from None
    except LearningError as exc:  # pragma: no cover - pydantic wraps it, kept for safety
        raise SettingsFileError(f"{source}: {exc}" if source else str(exc)) from None


def _daemon_learning_table(
    document: dict[str, Any], path: Path, actuator: str | None
) -> dict[str, Any]:
    """The ``[actuators.learning]`` table of one actuator of a daemon configuration."""
    entries = document["actuators"]
    if not isinstance(entries, list) or not all(isinstance(e, dict) for e in entries):
        raise SettingsFileError(f"{path}: 'actuators' must be a list of [[actuators]] tables")
    names = [str(e.get("name", "?")) for e in entries]
    if actuator is None:
        if len(entries) != 1:
            raise SettingsFileError(
                f"{path} configures {len(entries)} actuators ({', '.join(names)}): choose one "
                "with --actuator NAME"
            )
        chosen = entries[0]
    else:
        matches = [e for e in entries if e.get("name") == actuator]
        if not matches:
            raise SettingsFileError(
                f"{path} has no actuator {actuator!r} (it has: {', '.join(names) or 'none'})"
            )
        chosen = matches[0]
    table = chosen.get("learning", {})
    if not isinstance(table, dict):
        raise SettingsFileError(f"{path}: the learning of actuator {chosen.get('name')!r} "
                                "must be a table")
    return table


def load_learning_settings(
    path: Path | None,
    overrides: dict[str, Any] | None = None,
    actuator: str | None = None,
) -> LearningSettings:
    """Settings from a TOML file (defaults when ``path`` is None), with ``overrides`` (e.g.
    from the command line) applied on top.

    The file is either a learning settings file (a ``[learning]`` table) or a daemon
    configuration (``[[actuators]]`` entries, each with an ``[actuators.learning]`` table);
    ``actuator`` picks one of several actuators by name.
    """
    data: dict[str, Any] = {}
    source = ""  # the values come from the command line and the defaults
    if path is not None:
        source = str(path)
        document = read_toml(path, "learning settings")
        if "actuators" in document:
            data.update(_daemon_learning_table(document, path, actuator))
        else:
            unknown = sorted(set(document) - {"learning"})
            if unknown:
                raise SettingsFileError(
                    f"{path}: unknown top-level keys {unknown} (expected a [learning] table, "
                    "or [[actuators]] of a daemon configuration)"
                )
            if actuator is not None:
                raise SettingsFileError(
                    f"{path} is not a daemon configuration: --actuator needs [[actuators]]"
                )
            table = document.get("learning", {})
            if not isinstance(table, dict):
                raise SettingsFileError(f"{path}: 'learning' must be a table")
            data.update(table)
    elif actuator is not None:
        raise SettingsFileError("--actuator needs --config with a daemon configuration")
    data.update({k: v for k, v in (overrides or {}).items() if v is not None})
    return learning_settings(data, source)
