"""Actuator description: a frozen, validated parameter set, loaded from TOML.

Every physical constant of the simulated actuator lives here with its unit in the name.
The TOML files group the keys in sections (``[drive]``, ``[shear]``, ...) only for
readability; each key belongs to exactly one section and an unknown section or key is an
:class:`ActuatorConfigError` naming it. ``docs/simulator.md`` explains every value.
"""

from __future__ import annotations

import dataclasses
import math
import tomllib
from dataclasses import dataclass
from importlib import resources
from pathlib import Path
from typing import Any

from piezo_ilc.sim_bus.plant.errors import ActuatorConfigError

HYSTERESIS_MODELS = ("none", "prandtl-ishlinskii", "bouc-wen")
# Drift is a slow change (about 1 % per minute for the operation tests); more than this
# per minute is a different actuator, not drift.
MAX_DRIFT_PER_MINUTE = 0.1
# A drifting factor never leaves this band, however long the plant runs.
DRIFT_FACTOR_BOUNDS = (0.5, 1.5)
_PACKAGE = __name__.rpartition(".")[0]  # the shipped actuators live beside this module


@dataclass(frozen=True)
class ActuatorParams:
    """Physical parameters of one simulated walking piezo actuator (SI units)."""

    name: str = "default"
    description: str = ""
    # drive: amplifier range, output sampling, contact threshold, amplifier lag
    voltage_min: float = -250.0
    voltage_max: float = 250.0
    sample_rate_hz: float = 10_000.0
    contact_threshold_v: float = 0.0
    contact_preload_v: float = 0.5
    amplifier_lag: bool = True
    shear_time_constant_s: float = 50e-6
    clamp_time_constant_s: float = 250e-6
    # shear elements and the design values the waveform designer uses
    step_size_m_per_rad: float = 3e-7
    nominal_shear_gain_m_per_v: float = 3e-9
    shear_gain_group1_m_per_v: float = 3.09e-9
    shear_gain_group2_m_per_v: float = 2.91e-9
    # clamp elements and contacts
    clamp_gain_m_per_v: float = 3e-9
    clamp_tilt_group1_rad: float = 0.025
    clamp_tilt_group2_rad: float = -0.015
    engagement_offset_group1_m: float = 8e-9
    engagement_offset_group2_m: float = -5e-9
    slip_deflection_m: float = 25e-9
    contact_substeps: int = 1
    # rate-independent hysteresis of the shears
    hysteresis_model: str = "prandtl-ishlinskii"
    hysteresis_fraction: float = 0.15
    hysteresis_max_width_v: float = 40.0
    hysteresis_operators: int = 6
    # rate-dependent gain (quasi-static logarithmic creep)
    creep: bool = True
    creep_per_decade: float = 0.025
    creep_time_constant_s: float = 1e-3
    creep_reference_rate_v_per_s: float = 720.0
    # encoder
    encoder_period_m: float = 0.5e-6
    encoder_counts_per_period: int = 4096
    encoder_noise_m: float = 1e-9
    # time-domain disturbance
    vibration_amplitude_m: float = 0.0
    vibration_frequency_hz: float = 120.0
    # slow drift over the plant's running time (off by default): relative change per minute
    shear_gain_drift_per_minute: float = 0.0
    slip_deflection_drift_per_minute: float = 0.0

    def __post_init__(self) -> None:
        for field in dataclasses.fields(self):
            value = getattr(self, field.name)
            if field.type in ("float", float):
                if isinstance(value, bool) or not isinstance(value, int | float):
                    raise ActuatorConfigError(f"{field.name} must be a number, got {value!r}")
                if not math.isfinite(value):
                    raise ActuatorConfigError(f"{field.name} must be finite, got {value!r}")
                object.__setattr__(self, field.name, float(value))
            elif field.type in ("int", int):
                if isinstance(value, bool) or not isinstance(value, int):
                    raise ActuatorConfigError(f"{field.name} must be an integer, got {value!r}")
            elif field.type in ("bool", bool):
                if not isinstance(value, bool):
                    raise ActuatorConfigError(f"{field.name} must be true or false, got {value!r}")
            elif field.type in ("str", str) and not isinstance(value, str):
                raise ActuatorConfigError(f"{field.name} must be a string, got {value!r}")
        self._check_ranges()

    def _check_ranges(self) -> None:
        positive = (
            "voltage_max", "sample_rate_hz", "shear_time_constant_s", "clamp_time_constant_s",
            "step_size_m_per_rad", "nominal_shear_gain_m_per_v", "shear_gain_group1_m_per_v",
            "shear_gain_group2_m_per_v", "clamp_gain_m_per_v", "slip_deflection_m",
            "hysteresis_max_width_v", "creep_time_constant_s", "creep_reference_rate_v_per_s",
            "encoder_period_m", "vibration_frequency_hz", "contact_preload_v",
        )
        for name in positive:
            if getattr(self, name) <= 0.0:
                raise ActuatorConfigError(f"{name} must be > 0, got {getattr(self, name)}")
        non_negative = ("encoder_noise_m", "vibration_amplitude_m", "creep_per_decade")
        for name in non_negative:
            if getattr(self, name) < 0.0:
                raise ActuatorConfigError(f"{name} must be >= 0, got {getattr(self, name)}")
        for name in ("shear_gain_drift_per_minute", "slip_deflection_drift_per_minute"):
            if abs(getattr(self, name)) > MAX_DRIFT_PER_MINUTE:
                raise ActuatorConfigError(
                    f"|{name}| must be <= {MAX_DRIFT_PER_MINUTE} (a relative change per "
                    f"minute), got {getattr(self, name)}"
                )
        if not self.voltage_min < self.contact_threshold_v < self.voltage_max:
            raise ActuatorConfigError(
                "need voltage_min < contact_threshold_v < voltage_max, got "
                f"{self.voltage_min} < {self.contact_threshold_v} < {self.voltage_max}"
            )
        if self.hysteresis_model not in HYSTERESIS_MODELS:
            raise ActuatorConfigError(
                f"hysteresis_model must be one of {HYSTERESIS_MODELS}, "
                f"got {self.hysteresis_model!r}"
            )
        if not 0.0 <= self.hysteresis_fraction < 1.0:
            raise ActuatorConfigError(
                f"hysteresis_fraction must be in [0, 1), got {self.hysteresis_fraction}"
            )
        if not 1 <= self.hysteresis_operators <= 64:
            raise ActuatorConfigError(
                f"hysteresis_operators must be in 1..64, got {self.hysteresis_operators}"
            )
        if not 1 <= self.contact_substeps <= 32:
            raise ActuatorConfigError(
                f"contact_substeps must be in 1..32, got {self.contact_substeps}"
            )
        if self.encoder_counts_per_period < 4:
            raise ActuatorConfigError(
                f"encoder_counts_per_period must be >= 4, got {self.encoder_counts_per_period}"
            )
        if self.creep_per_decade >= 0.2:
            raise ActuatorConfigError(
                f"creep_per_decade must be < 0.2 (a gain change per decade), got "
                f"{self.creep_per_decade}"
            )
        for name in ("clamp_tilt_group1_rad", "clamp_tilt_group2_rad"):
            if abs(getattr(self, name)) > 0.2:
                raise ActuatorConfigError(f"|{name}| must be <= 0.2 rad, got {getattr(self, name)}")
        if self.vibration_frequency_hz >= self.sample_rate_hz / 2.0:
            raise ActuatorConfigError(
                "vibration_frequency_hz must be below the Nyquist frequency "
                f"{self.sample_rate_hz / 2.0} Hz, got {self.vibration_frequency_hz}"
            )

    @property
    def metres_per_count(self) -> float:
        """Encoder resolution [m]: signal period / interpolation counts per period."""
        return self.encoder_period_m / self.encoder_counts_per_period

    @property
    def drifts(self) -> bool:
        """True when any slow drift is configured."""
        rates = (self.shear_gain_drift_per_minute, self.slip_deflection_drift_per_minute)
        return any(rate != 0.0 for rate in rates)

    def without_drift(self) -> ActuatorParams:
        """The same actuator with every slow drift off."""
        return self.replace(shear_gain_drift_per_minute=0.0, slip_deflection_drift_per_minute=0.0)

    @property
    def shear_gains_m_per_v(self) -> tuple[float, float]:
        """Quasi-static shear gains of group 1 and group 2 [m/V]."""
        return (self.shear_gain_group1_m_per_v, self.shear_gain_group2_m_per_v)

    def replace(self, **changes: Any) -> ActuatorParams:
        """A validated copy with ``changes`` applied (unknown names are errors)."""
        unknown = set(changes) - {f.name for f in dataclasses.fields(self)}
        if unknown:
            raise ActuatorConfigError(f"unknown actuator parameter(s): {sorted(unknown)}")
        return dataclasses.replace(self, **changes)

    def without_alpha_reproducible(self) -> ActuatorParams:
        """Every α-reproducible disturbance source off (gains nominal, no tilt, no
        engagement offset, no hysteresis); noise, vibration and rate effects unchanged."""
        return self.replace(
            shear_gain_group1_m_per_v=self.nominal_shear_gain_m_per_v,
            shear_gain_group2_m_per_v=self.nominal_shear_gain_m_per_v,
            clamp_tilt_group1_rad=0.0,
            clamp_tilt_group2_rad=0.0,
            engagement_offset_group1_m=0.0,
            engagement_offset_group2_m=0.0,
            hysteresis_model="none",
        )

    def without_rate_effects(self) -> ActuatorParams:
        """Amplifier lag and creep off; everything else unchanged."""
        return self.replace(amplifier_lag=False, creep=False)

    def measurement_only(self) -> ActuatorParams:
        """Every disturbance of the mechanics off (α-reproducible sources, rate effects,
        drift); the encoder's noise and quantisation and the vibration stay."""
        return self.without_alpha_reproducible().without_rate_effects().without_drift()

    def ideal(self) -> ActuatorParams:
        """Every disturbance off: the mechanics should follow κ·α exactly."""
        return self.measurement_only().replace(encoder_noise_m=0.0, vibration_amplitude_m=0.0)


SECTIONS: dict[str, tuple[str, ...]] = {
    "actuator": ("name", "description"),
    "drive": (
        "voltage_min", "voltage_max", "sample_rate_hz", "contact_threshold_v",
        "contact_preload_v", "amplifier_lag", "shear_time_constant_s", "clamp_time_constant_s",
    ),
    "shear": (
        "step_size_m_per_rad", "nominal_shear_gain_m_per_v", "shear_gain_group1_m_per_v",
        "shear_gain_group2_m_per_v",
    ),
    "clamp": (
        "clamp_gain_m_per_v", "clamp_tilt_group1_rad", "clamp_tilt_group2_rad",
        "engagement_offset_group1_m", "engagement_offset_group2_m", "slip_deflection_m",
        "contact_substeps",
    ),
    "hysteresis": (
        "hysteresis_model", "hysteresis_fraction", "hysteresis_max_width_v",
        "hysteresis_operators",
    ),
    "creep": (
        "creep", "creep_per_decade", "creep_time_constant_s", "creep_reference_rate_v_per_s",
    ),
    "encoder": ("encoder_period_m", "encoder_counts_per_period", "encoder_noise_m"),
    "vibration": ("vibration_amplitude_m", "vibration_frequency_hz"),
    "drift": ("shear_gain_drift_per_minute", "slip_deflection_drift_per_minute"),
}


def params_from_mapping(document: dict[str, Any], *, source: str = "<mapping>") -> ActuatorParams:
    """Build :class:`ActuatorParams` from a parsed TOML document (sections of keys)."""
    values: dict[str, Any] = {}
    for section, table in document.items():
        if section not in SECTIONS:
            raise ActuatorConfigError(
                f"{source}: unknown section [{section}] (known: {', '.join(SECTIONS)})"
            )
        if not isinstance(table, dict):
            raise ActuatorConfigError(f"{source}: [{section}] must be a table")
        for key, value in table.items():
            if key not in SECTIONS[section]:
                raise ActuatorConfigError(f"{source}: unknown key {key!r} in [{section}]")
            values[key] = value
    try:
        return ActuatorParams(**values)
    except ActuatorConfigError as exc:
        raise ActuatorConfigError(f"{source}: {exc}") from exc


def builtin_actuators() -> tuple[str, ...]:
    """Names of the actuator descriptions shipped with the package."""
    folder = resources.files(_PACKAGE).joinpath("actuators")
    return tuple(sorted(p.name[:-5] for p in folder.iterdir() if p.name.endswith(".toml")))


def load_actuator(name_or_path: str | Path) -> ActuatorParams:
    """Load a shipped actuator by name ("default", "stiff-hysteretic") or a TOML file."""
    text: str
    source = str(name_or_path)
    if isinstance(name_or_path, str) and name_or_path in builtin_actuators():
        resource = resources.files(_PACKAGE).joinpath("actuators", f"{name_or_path}.toml")
        text = resource.read_text(encoding="utf-8")
    else:
        path = Path(name_or_path)
        if not path.is_file():
            raise ActuatorConfigError(
                f"no actuator named {source!r} (shipped: {', '.join(builtin_actuators())}) "
                "and no such file"
            )
        try:
            text = path.read_text(encoding="utf-8")
        except (OSError, UnicodeDecodeError) as exc:
            raise ActuatorConfigError(f"{source}: cannot read: {exc}") from exc
    try:
        document = tomllib.loads(text)
    except tomllib.TOMLDecodeError as exc:
        raise ActuatorConfigError(f"{source}: invalid TOML: {exc}") from exc
    return params_from_mapping(document, source=source)
