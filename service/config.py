"""Daemon configuration: a TOML file plus ``PIEZO_ILC_...`` environment overrides.

Every model forbids unknown keys, so a typo is an error that names the key rather than a
setting silently ignored. ``load_config`` turns every failure (missing file, TOML syntax,
validation) into one ``ConfigError`` whose message lists each offending key path.

Environment overrides use ``__`` between levels, e.g. ``PIEZO_ILC_LEDGER__PATH=/var/x.db``
or ``PIEZO_ILC_ZENOH__LISTEN='["tcp/127.0.0.1:7448"]'`` (complex values as JSON); they
take precedence over the file.
"""

from __future__ import annotations

import math
import os
from enum import StrEnum
from pathlib import Path
from typing import Any

from pydantic import BaseModel, ConfigDict, Field, ValidationError, field_validator, model_validator
from pydantic_settings import BaseSettings, PydanticBaseSettingsSource, SettingsConfigDict

from piezo_ilc.service.api.models import MAX_STEP_FREQUENCY_HZ
from piezo_ilc.service.config_files import (
    SettingsFileError,
    describe_validation_error,
    read_toml,
)
from piezo_ilc.service.learning_config import LearningSettings
from piezo_ilc.service.learning_worker import WorkerKind
from piezo_ilc.service.zenoh_api.settings import ZenohSettings

ENV_PREFIX = "PIEZO_ILC_"
ENV_NESTED_DELIMITER = "__"
DEFAULT_METRES_PER_COUNT = 0.5e-6 / 4096  # 0.5 µm encoder signal period, 4096 counts
DEFAULT_STEP_FREQUENCIES_HZ = (1.0, 10.0, 21.0, 17.0)  # the paper's Fig. 10 schedule


class ConfigError(ValueError):
    """The configuration is unreadable or invalid; the message names each bad key."""


class _Strict(BaseModel):
    model_config = ConfigDict(extra="forbid")


class LedgerSettings(_Strict):
    """Where the SQLite ledger lives and how much raw data it keeps."""

    path: Path = Path("piezo-ilc-ledger.sqlite3")
    raw_sample_retention_trials: int = Field(
        50, ge=0, description="raw samples kept for the newest N trials per axis (0: none)"
    )


class BusSettings(_Strict):
    """python-can bus selection; mirrors ``drivers.bus.BusConfig``."""

    interface: str = "virtual"
    channel: str = "piezo0"
    bitrate: int = Field(1_000_000, gt=0)
    fd: bool = False
    data_bitrate: int | None = Field(None, gt=0)
    options: dict[str, str | int | float | bool] = Field(
        default_factory=dict, description="extra keyword arguments for can.Bus (e.g. host)"
    )
    log_path: Path | None = Field(
        None, description="record all traffic (.blf or .asc), replayable with can.player"
    )

    @field_validator("log_path")
    @classmethod
    def _log_format(cls, value: Path | None) -> Path | None:
        if value is not None and value.suffix.lower() not in (".blf", ".asc"):
            raise ValueError(f"log_path must end in .blf or .asc, got {value}")
        return value

    @field_validator("interface")
    @classmethod
    def _no_multicast(cls, value: str) -> str:
        if value == "udp_multicast":
            raise ValueError("udp_multicast is not allowed (loopback only); use 'remote'")
        return value

    def key(self) -> tuple[str, str]:
        """Identity of the physical bus (boards sharing it share one python-can bus)."""
        return (self.interface, self.channel)


class ProfileKind(StrEnum):
    """How f_alpha varies inside one trial."""

    CONSTANT = "constant"  # trial i runs at frequencies[i % n]
    SEGMENTS = "segments"  # each trial steps through all frequencies, rotated by i
    RAMPS = "ramps"  # trial i ramps linearly from frequencies[i % n] to frequencies[i+1 % n]


class CampaignSettings(_Strict):
    """The sequence of trials one axis runs."""

    trials: int = Field(20, ge=1, le=100_000)
    step_frequencies_hz: list[float] = Field(
        default_factory=lambda: list(DEFAULT_STEP_FREQUENCIES_HZ), min_length=1
    )
    profile: ProfileKind = ProfileKind.CONSTANT
    cycles_per_trial: int | None = Field(
        None, ge=1, le=10_000, description="whole cycles per trial; None: use min_duration_s"
    )
    min_duration_s: float = Field(
        1.0, gt=0.0, le=3600.0, description="without cycles_per_trial: cover at least this"
    )
    min_cycles: int = Field(2, ge=1, le=10_000, description="never fewer whole cycles")
    settle_s: float = Field(
        0.2, ge=0.0, le=60.0, description="pause between trials (board stopped, held)"
    )

    @field_validator("step_frequencies_hz")
    @classmethod
    def _frequencies_in_range(cls, values: list[float]) -> list[float]:
        for f in values:
            if not (math.isfinite(f) and 0.0 < f <= MAX_STEP_FREQUENCY_HZ):
                raise ValueError(f"step frequency {f} Hz is not in (0, {MAX_STEP_FREQUENCY_HZ}]")
        return values


class DivergenceSettings(_Strict):
    """Parameters of ``service.axis.divergence.DivergenceGuard``."""

    enabled: bool = True
    growth_tolerance: float = Field(0.5, gt=0.0, le=100.0)
    window: int = Field(2, ge=1, le=100)
    frequency_match: float = Field(0.2, ge=0.0, le=100.0)
    absolute_tolerance_m: float = Field(0.0, ge=0.0)


class ActuatorConfig(_Strict):
    """One actuator axis: which board, how to learn and what to run."""

    name: str = Field(pattern=r"^[A-Za-z0-9_\-]{1,64}$")
    bus: BusSettings = Field(default_factory=BusSettings)
    node_id: int = Field(1, ge=0, le=127)
    fd: bool = Field(False, description="use CAN FD frames for this board")
    metres_per_count: float = Field(DEFAULT_METRES_PER_COUNT, gt=0.0)
    learning: LearningSettings = Field(default_factory=LearningSettings)
    campaign: CampaignSettings = Field(default_factory=CampaignSettings)
    autostart: bool = Field(False, description="start (or resume) the campaign at daemon start")
    divergence: DivergenceSettings = Field(default_factory=DivergenceSettings)
    min_alpha_coverage_cycles: float = Field(
        1.0, gt=0.0, description="refuse to learn from a trial covering less than this"
    )
    max_loss_fraction: float = Field(
        0.5, ge=0.0, le=1.0, description="refuse to learn when more samples were lost"
    )


class DaemonConfig(BaseSettings):
    """Whole daemon: ledger, Zenoh, actuators. Build with ``load_config``."""

    model_config = SettingsConfigDict(
        env_prefix=ENV_PREFIX,
        env_nested_delimiter=ENV_NESTED_DELIMITER,
        extra="forbid",
        case_sensitive=False,
    )

    ledger: LedgerSettings = Field(default_factory=LedgerSettings)
    zenoh: ZenohSettings = Field(default_factory=ZenohSettings)
    zenoh_enabled: bool = Field(True, description="publish status and answer commands")
    status_period_s: float = Field(0.25, gt=0.0, le=60.0)
    telemetry_decimation: int = Field(100, ge=1, description="publish every Nth sample")
    log_level: str = Field("INFO", pattern="^(DEBUG|INFO|WARNING|ERROR)$")
    learning_worker: WorkerKind = Field(
        WorkerKind.PROCESS, description="learn in worker processes (own GIL) or threads"
    )
    learning_processes: int = Field(2, ge=1, le=64, description="at most this many children")
    actuators: list[ActuatorConfig] = Field(min_length=1)

    @classmethod
    def settings_customise_sources(
        cls,
        settings_cls: type[BaseSettings],
        init_settings: PydanticBaseSettingsSource,
        env_settings: PydanticBaseSettingsSource,
        dotenv_settings: PydanticBaseSettingsSource,
        file_secret_settings: PydanticBaseSettingsSource,
    ) -> tuple[PydanticBaseSettingsSource, ...]:
        # Environment first: an override set by the operator beats the file.
        return (env_settings, init_settings)

    @model_validator(mode="after")
    def _unique_axes(self) -> DaemonConfig:
        names = [a.name for a in self.actuators]
        duplicates = sorted({n for n in names if names.count(n) > 1})
        if duplicates:
            raise ValueError(f"actuator names must be unique, repeated: {duplicates}")
        seen: dict[tuple[str, str, int], str] = {}
        for axis in self.actuators:
            key = (*axis.bus.key(), axis.node_id)
            if key in seen:
                raise ValueError(
                    f"actuators {seen[key]!r} and {axis.name!r} share node_id {axis.node_id} "
                    f"on bus {axis.bus.interface}:{axis.bus.channel}"
                )
            seen[key] = axis.name
        return self


def _format_validation_error(error: ValidationError, source: str) -> str:
    lines = [f"invalid configuration {source}:"]
    lines += [f"  {line}" for line in describe_validation_error(error)]
    return "\n".join(lines)


def _check_env_keys(environ: dict[str, str] | os._Environ[str]) -> None:
    known = {name.upper() for name in DaemonConfig.model_fields}
    for key in environ:
        if not key.upper().startswith(ENV_PREFIX):
            continue
        top = key.upper()[len(ENV_PREFIX) :].split(ENV_NESTED_DELIMITER)[0]
        if top not in known:
            raise ConfigError(
                f"unknown environment override {key}: no configuration key {top.lower()!r}"
            )


def config_from_mapping(data: dict[str, Any], source: str = "<mapping>") -> DaemonConfig:
    """Validate a parsed configuration (plus environment overrides)."""
    _check_env_keys(os.environ)
    try:
        return DaemonConfig(**data)
    except ValidationError as exc:
        raise ConfigError(_format_validation_error(exc, source)) from exc


def load_config(path: str | Path) -> DaemonConfig:
    """Read and validate a TOML configuration file.

    Raises
    ------
    ConfigError
        The file is missing or unreadable, is not valid TOML, or fails validation (the
        message names each key and what is wrong with it).
    """
    try:
        data = read_toml(path, "configuration")
    except SettingsFileError as exc:
        raise ConfigError(str(exc)) from exc
    return config_from_mapping(data, source=str(path))
