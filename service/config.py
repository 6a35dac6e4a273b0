"""Daemon configuration: a TOML file plus ``PIEZO_ILC_...`` environment overrides.

Every model forbids unknown keys, so a typo is an error that names the key rather than a
setting silently ignored. Values are taken as written: a number key refuses ``true`` and
``"5"``, an integer key refuses ``1.5``, a yes/no key refuses ``1``, and no number may be
``inf`` or ``nan`` (:func:`loose_values`). ``load_config`` turns every failure (missing
file, TOML syntax, validation) into one ``ConfigError`` whose message lists each offending
key path.

Environment overrides use ``__`` between levels, e.g. ``PIEZO_ILC_LEDGER__PATH=/var/x.db``
or ``PIEZO_ILC_ZENOH__LISTEN='["tcp/127.0.0.1:7448"]'`` (complex values as JSON); they
take precedence over the file. An environment value is text; it is read as a TOML value
where the key takes a number or a yes/no (``PIEZO_ILC_STATUS_PERIOD_S=0.5``,
``PIEZO_ILC_ZENOH_ENABLED=false``) and then checked like a value from the file.
"""

from __future__ import annotations

import math
import os
import tomllib
import types
from collections.abc import Iterator, Mapping
from enum import StrEnum
from pathlib import Path
from typing import Annotated, Any, Self, Union, get_args, get_origin

from pydantic import BaseModel, ConfigDict, Field, ValidationError, field_validator, model_validator
from pydantic.fields import FieldInfo
from pydantic_core import PydanticCustomError
from pydantic_settings import (
    BaseSettings,
    PydanticBaseSettingsSource,
    SettingsConfigDict,
    SettingsError,
)

from piezo_ilc.drivers.errors import ProtocolError
from piezo_ilc.drivers.protocol.constants import (
    DAC_FULL_SCALE_V,
    NODE_COUNT,
    SAMPLE_RATE_HZ,
    TELEMETRY_CLASSIC_DECIMATION,
)
from piezo_ilc.drivers.recording import check_rotation, recording_format
from piezo_ilc.service.api.models import (
    MAX_STEP_FREQUENCY_HZ,
    MIN_MOTION_STEP_FREQUENCY_HZ,
    MIN_STEP_RATE_HZ_PER_S,
)
from piezo_ilc.service.config_files import (
    SettingsFileError,
    describe_validation_error,
    key_path,
    read_toml,
)
from piezo_ilc.service.learning_config import LearningSettings
from piezo_ilc.service.learning_worker import WorkerKind
from piezo_ilc.service.ledger.ledger import DEFAULT_STATE_RETENTION, DEFAULT_TRIAL_RETENTION
from piezo_ilc.service.logs import LogFormat
from piezo_ilc.service.zenoh_api.settings import ZenohSettings

ENV_PREFIX = "PIEZO_ILC_"
ENV_NESTED_DELIMITER = "__"
DEFAULT_METRES_PER_COUNT = 0.5e-6 / 4096  # 0.5 µm encoder signal period, 4096 counts
DEFAULT_STEP_FREQUENCIES_HZ = (1.0, 10.0, 21.0, 17.0)  # the paper's Fig. 10 schedule


class ConfigError(ValueError):
    """The configuration is unreadable or invalid; the message names each bad key."""


LOOSE_VALUE_ERROR = "loose_value"  # pydantic error type of the values loose_values refuses


def _shown(value: object) -> str:
    if isinstance(value, bool):
        return f"a yes/no value ({str(value).lower()})"
    if isinstance(value, str):
        return f"the text {value!r}"
    if isinstance(value, int | float):
        return repr(value)
    return f"a {type(value).__name__}"


def _scalar_problem(value: object, annotation: object) -> str | None:
    """Why ``value`` is not taken as written for a key of type ``annotation``, or None."""
    if annotation is bool:
        return None if isinstance(value, bool) else f"expected true or false, got {_shown(value)}"
    if annotation is int:
        if isinstance(value, bool) or not isinstance(value, int):
            return f"expected a whole number, got {_shown(value)}"
    elif annotation is float:
        if isinstance(value, bool) or not isinstance(value, int | float):
            return f"expected a number, got {_shown(value)}"
        if not math.isfinite(value):
            return f"expected a finite number, got {value}"
    return None


def _value_problems(value: object, annotation: Any, where: tuple[int | str, ...]) -> Iterator[str]:
    origin, args = get_origin(annotation), get_args(annotation)
    if origin is Annotated:
        yield from _value_problems(value, args[0], where)
    elif isinstance(annotation, type) and issubclass(annotation, BaseModel):
        if isinstance(value, Mapping):
            yield from _model_problems(value, annotation, where)
    elif origin in (Union, types.UnionType):
        # Optional[X], and float | tuple[float, ...]: judge by the shape of the value.
        options = [a for a in args if a is not type(None)]
        if value is None:
            return
        sequences = [a for a in options if get_origin(a) in (list, tuple)]
        if isinstance(value, list | tuple) and sequences:
            yield from _value_problems(value, sequences[0], where)
            return
        scalars = [a for a in options if get_origin(a) is None]
        if len(scalars) == 1:  # a mixed scalar union (bus options) is pydantic's to judge
            yield from _value_problems(value, scalars[0], where)
    elif origin in (list, tuple):
        if isinstance(value, list | tuple) and args:
            for index, item in enumerate(value):
                yield from _value_problems(item, args[0], (*where, index))
    else:
        problem = _scalar_problem(value, annotation)
        if problem is not None:
            yield f"{key_path(where)}: {problem}"


def _model_problems(
    data: Mapping[str, Any], model: type[BaseModel], where: tuple[int | str, ...]
) -> Iterator[str]:
    fields: dict[str, FieldInfo] = model.model_fields
    for key, value in data.items():
        if key in fields:  # an unknown key is pydantic's to name
            yield from _value_problems(value, fields[key].annotation, (*where, key))


def loose_values(data: Mapping[str, Any], model: type[BaseModel]) -> list[str]:
    """``key: problem`` for every value that pydantic would otherwise coerce.

    pydantic's lax mode turns ``true`` into 1, ``"5"`` into 5 and ``1.0`` into an integer,
    and lets ``inf``/``nan`` through a ``gt=0`` bound; a configuration states what it
    means, so each of these is refused with the key that holds it.
    """
    return list(_model_problems(data, model, ()))


def _env_value(text: str) -> object:
    """An environment value read as a TOML value (``0.5``, ``false``); text otherwise."""
    try:
        return tomllib.loads(f"value = {text}")["value"]
    except tomllib.TOMLDecodeError:
        return text


def _typed_env(data: Mapping[str, Any], model: type[BaseModel]) -> dict[str, Any]:
    """Environment overrides with number and yes/no leaves converted from text."""
    typed: dict[str, Any] = {}
    for key, value in data.items():
        field = model.model_fields.get(key)
        annotation = field.annotation if field is not None else None
        if isinstance(value, Mapping) and isinstance(annotation, type) and issubclass(
            annotation, BaseModel
        ):
            typed[key] = _typed_env(value, annotation)
        elif isinstance(value, str) and _takes_scalar(annotation):
            typed[key] = _env_value(value)
        else:
            typed[key] = value
    return typed


def _takes_scalar(annotation: Any) -> bool:
    """Whether a key of this type takes a number or a yes/no (possibly optional)."""
    if get_origin(annotation) in (Union, types.UnionType):
        return any(_takes_scalar(a) for a in get_args(annotation))
    return annotation in (bool, int, float)


class _Strict(BaseModel):
    model_config = ConfigDict(extra="forbid")


class LedgerSettings(_Strict):
    """Where the SQLite ledger lives and how much raw data it keeps."""

    path: Path = Path("piezo-ilc-ledger.sqlite3")
    raw_sample_retention_trials: int = Field(
        50, ge=0,
        description="raw samples kept for the newest N campaign trials per axis, and apart "
        "for its newest N operation windows (0: none)",
    )
    trial_retention: int = Field(
        DEFAULT_TRIAL_RETENTION, ge=1,
        description="trial rows kept per axis and kind: the newest N, and every trial of an "
        "unfinished campaign",
    )
    state_retention: int = Field(
        DEFAULT_STATE_RETENTION, ge=1,
        description="learned states kept per axis: the newest N, the current, the best, and "
        "every state a kept trial names",
    )


class BusSettings(_Strict):
    """python-can bus selection; mirrors ``drivers.bus.BusConfig``.

    ``interface`` and ``channel`` have no defaults: a board is on a bus someone named.
    """

    interface: str = Field(description="python-can interface (socketcan, virtual, remote, ...)")
    channel: str = Field(description="channel of that interface (can0, vcan0, host:port, ...)")
    bitrate: int = Field(1_000_000, gt=0)
    fd: bool = False
    data_bitrate: int | None = Field(None, gt=0)
    options: dict[str, str | int | float | bool] = Field(
        default_factory=dict, description="extra keyword arguments for can.Bus (e.g. host)"
    )
    log_path: Path | None = Field(
        None,
        description="record all traffic (format by suffix: .asc .blf .csv .log .trc .mf4, "
        ".asc.gz ...), replayable with python -m can.player",
    )
    log_max_bytes: int | None = Field(
        None, gt=0, description="start a new recording file at this size (.asc .blf .csv .log)"
    )
    receive_buffer_bytes: int | None = Field(
        None, gt=0, description="SO_RCVBUF of the SocketCAN socket (socketcan only)"
    )

    @field_validator("log_path")
    @classmethod
    def _log_format(cls, value: Path | None) -> Path | None:
        if value is not None:
            try:
                recording_format(value)
            except ProtocolError as exc:
                raise ValueError(str(exc)) from None
        return value

    @model_validator(mode="after")
    def _rotation(self) -> Self:
        if self.log_path is None:
            if self.log_max_bytes is not None:
                raise ValueError("log_max_bytes needs a log_path")
            return self
        try:
            check_rotation(self.log_path, self.log_max_bytes)
        except ProtocolError as exc:
            raise ValueError(str(exc)) from None
        return self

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
        default_factory=lambda: list(DEFAULT_STEP_FREQUENCIES_HZ), min_length=1,
        description="f_alpha of successive trials [Hz], signed: negative walks backward "
        "(-x) and learns the backward tables; e.g. [1, -1, 10, -10, 21, -21, 17, -17] "
        "alternates, so the campaign stays near where it started",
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
        0.0, ge=0.0, le=60.0,
        description="pause between trials, board standing (0: walk through, switch tables "
        "while walking)",
    )

    @field_validator("step_frequencies_hz")
    @classmethod
    def _frequencies_in_range(cls, values: list[float]) -> list[float]:
        for f in values:
            if not (math.isfinite(f) and 0.0 < abs(f) <= MAX_STEP_FREQUENCY_HZ):
                raise ValueError(
                    f"step frequency {f} Hz is not in [-{MAX_STEP_FREQUENCY_HZ}, 0) or "
                    f"(0, {MAX_STEP_FREQUENCY_HZ}] (the sign is the walking direction)"
                )
        return values

    @model_validator(mode="after")
    def _one_direction_per_trial(self) -> Self:
        """A trial walks one way (its window must be monotone in α): a stepped profile
        needs one sign throughout, a ramp the same sign at both ends."""
        freqs = self.step_frequencies_hz
        signs = [f > 0.0 for f in freqs]
        if self.profile is ProfileKind.SEGMENTS and len(set(signs)) > 1:
            raise ValueError(
                "profile 'segments' steps through every frequency in one trial: they must "
                f"share a sign (one walking direction), got {freqs}"
            )
        if self.profile is ProfileKind.RAMPS:
            for i, f in enumerate(freqs):
                following = freqs[(i + 1) % len(freqs)]
                if (f > 0.0) != (following > 0.0):
                    raise ValueError(
                        f"profile 'ramps' ramps from {f:g} to {following:g} Hz within a "
                        "trial, through a stand: a ramp's ends must share a sign"
                    )
        return self


class DivergenceSettings(_Strict):
    """Parameters of ``service.axis.divergence.DivergenceGuard``."""

    enabled: bool = True
    growth_tolerance: float = Field(0.5, gt=0.0, le=100.0)
    window: int = Field(2, ge=1, le=100)
    frequency_match: float = Field(0.2, ge=0.0, le=100.0)
    absolute_tolerance_m: float = Field(0.0, ge=0.0)


class WindowDirections(StrEnum):
    """Which operation windows are learned from, by the direction the mover walked."""

    FORWARD = "forward"  # alpha rising, as in the campaigns that learned the tables
    BACKWARD = "backward"
    BOTH = "both"


class OperationSettings(_Strict):
    """Positioning with the learned waveforms (``service.axis.motion``): limits, the
    trajectory's bounds, the position loop, settling and learning in operation."""

    min_position_m: float = Field(-1e-3, description="soft limit: no move or jog below this")
    max_position_m: float = Field(1e-3, description="soft limit: no move or jog above this")
    # lower bounds: a move must end in bounded time (the planner refuses slower bounds)
    max_step_frequency_hz: float = Field(
        21.0, ge=MIN_MOTION_STEP_FREQUENCY_HZ, le=MAX_STEP_FREQUENCY_HZ,
        description="|f_alpha| bound of trajectories",
    )
    max_step_rate_hz_per_s: float = Field(
        200.0, ge=MIN_STEP_RATE_HZ_PER_S, le=100_000.0,
        description="|df_alpha/dt| bound of trajectories",
    )
    landing_step_frequency_hz: float = Field(
        1.0, ge=0.0, le=MAX_STEP_FREQUENCY_HZ,
        description="every stop ends from this |f_alpha| at the landing rate (0: none)",
    )
    landing_rate_hz_per_s: float = Field(
        10.0, ge=MIN_STEP_RATE_HZ_PER_S, le=100_000.0, description="|df_alpha/dt| of the landing"
    )
    position_gain_per_s: float = Field(
        40.0, ge=1.0, le=255.0,
        description="bandwidth of the board's position loop on its encoder (HOLD gain) [1/s]",
    )
    position_correction_hz: float = Field(
        2.0, ge=0.25, le=15.75,
        description="largest |f_alpha| the board's position loop adds to the planned motion",
    )
    position_tolerance_m: float = Field(
        5e-9, gt=0.0, le=1e-3, description="in position: |y - target| within this ..."
    )
    settle_hold_s: float = Field(0.05, ge=0.0, le=10.0, description="... for this long [s]")
    following_error_limit_m: float = Field(
        1e-6, gt=0.0, le=1e-2, description="halt with a fault beyond this |y - y_ref| [m]"
    )
    learning: bool = Field(True, description="learn from operation windows (set can switch)")
    learning_gain_fraction: float = Field(
        0.5, gt=0.0, le=1.0,
        description="operation windows learn with this fraction of the campaign's gamma",
    )
    learning_window_cycles: int = Field(
        5, ge=1, le=10_000, description="whole cycles of motion in one direction per window"
    )
    learning_directions: WindowDirections = Field(
        WindowDirections.FORWARD,
        description="learn from windows walked this way (the others are recorded only)",
    )
    switch_margin_cycles: float = Field(
        1.5, ge=1.0, le=100.0,
        description="activate new tables only with this many cycles still to walk",
    )

    @model_validator(mode="after")
    def _limits_in_order(self) -> OperationSettings:
        if not self.min_position_m < self.max_position_m:
            raise ValueError(
                f"min_position_m ({self.min_position_m}) must be below max_position_m "
                f"({self.max_position_m})"
            )
        return self


class MotionSettings(_Strict):
    """Board-timed motion (protocol v3): how far ahead the host queues, how the board stops
    on its own when the queue runs dry or the host falls silent."""

    lead_s: float = Field(
        0.25, ge=0.05, le=2.0,
        description="motion is queued on the board this far ahead of its clock [s]",
    )
    deceleration_hz_per_s: float = Field(
        200.0, gt=0.0, le=6553.5,
        description="|df_alpha/dt| of the board's controlled stop (underrun, host timeout)",
    )
    host_timeout_s: float = Field(
        1.0, ge=0.1, le=60.0,
        description="the board stops (controlled) when the host is silent this long [s]",
    )


def telemetry_rate_hz(fd: bool) -> float:
    """Samples per second the board's telemetry carries (one per block on classic CAN)."""
    return SAMPLE_RATE_HZ / (1 if fd else TELEMETRY_CLASSIC_DECIMATION)


class ActuatorConfig(_Strict):
    """One actuator axis: which board, how to learn and what to run."""

    name: str = Field(pattern=r"^[A-Za-z0-9_\-]{1,64}$")
    bus: BusSettings = Field(description="the [actuators.bus] table: which CAN bus")
    node_id: int = Field(1, description=f"CAN node id of the board, 0..{NODE_COUNT - 1}")
    fd: bool = Field(False, description="use CAN FD frames for this board")
    metres_per_count: float = Field(DEFAULT_METRES_PER_COUNT, gt=0.0)
    learning: LearningSettings = Field(default_factory=LearningSettings)
    campaign: CampaignSettings = Field(default_factory=CampaignSettings)
    operation: OperationSettings = Field(default_factory=OperationSettings)
    motion: MotionSettings = Field(default_factory=MotionSettings)
    autostart: bool = Field(False, description="start (or resume) the campaign at daemon start")
    divergence: DivergenceSettings = Field(default_factory=DivergenceSettings)
    min_alpha_coverage_cycles: float = Field(
        1.0, gt=0.0, description="refuse to learn from a trial covering less than this"
    )
    max_loss_fraction: float = Field(
        0.5, ge=0.0, le=1.0, description="refuse to learn when more samples were lost"
    )

    @field_validator("node_id")
    @classmethod
    def _node_in_protocol_range(cls, value: int) -> int:
        if not 0 <= value < NODE_COUNT:
            raise ValueError(
                f"node_id {value} is outside the protocol's node range 0..{NODE_COUNT - 1} "
                "(the low four bits of every CAN identifier)"
            )
        return value

    @model_validator(mode="after")
    def _trials_can_be_learned(self) -> ActuatorConfig:
        # imported here: service.axis imports this module (the rule is the campaign's,
        # the one `set` applies; the configuration must not accept what `set` refuses)
        from piezo_ilc.service.axis.campaign import trial_length_problem

        problem = trial_length_problem(
            self.campaign, self.learning.to_rate_aware_config(), telemetry_rate_hz(self.fd))
        if problem is not None:
            raise ValueError(f"campaign: {problem}")
        return self

    @field_validator("learning")
    @classmethod
    def _voltages_the_board_can_output(cls, value: LearningSettings) -> LearningSettings:
        if value.voltage_max > DAC_FULL_SCALE_V:
            raise ValueError(
                f"voltage_max = {value.voltage_max:g} V is above the board's DAC full scale "
                f"(DAC_FULL_SCALE_V = {DAC_FULL_SCALE_V:g} V)"
            )
        return value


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
    log_format: LogFormat = Field(
        LogFormat.LOGFMT, description="logfmt (key=value) or json (one object per line)"
    )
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
        return (_TypedEnvSource(settings_cls, env_settings), init_settings)

    @model_validator(mode="before")
    @classmethod
    def _values_as_written(cls, data: Any) -> Any:
        if isinstance(data, Mapping):
            problems = loose_values(data, cls)
            if problems:
                raise PydanticCustomError(
                    LOOSE_VALUE_ERROR, "{problems}", {"problems": "\n".join(problems)}
                )
        return data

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


class _TypedEnvSource(PydanticBaseSettingsSource):
    """pydantic-settings' environment source, numbers and yes/no read from their text."""

    def __init__(self, settings_cls: type[BaseSettings], env: PydanticBaseSettingsSource):
        super().__init__(settings_cls)
        self._env = env

    def get_field_value(self, field: FieldInfo, field_name: str) -> tuple[Any, str, bool]:
        return self._env.get_field_value(field, field_name)

    def __call__(self) -> dict[str, Any]:
        return _typed_env(self._env(), self.settings_cls)


def _format_validation_error(error: ValidationError, source: str) -> str:
    lines = [f"invalid configuration {source}:"]
    for item in error.errors(include_url=False):
        if item["type"] == LOOSE_VALUE_ERROR:
            lines += [f"  {line}" for line in str(item["ctx"]["problems"]).splitlines()]
    if len(lines) == 1:
        # pydantic words a validator's own message as "Value error, ..."; the message is
        # the plain sentence.
        lines += [
            "  " + line.replace(": Value error, ", ": ", 1)
            for line in describe_validation_error(error)
        ]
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
    except SettingsError as exc:  # an environment override that is not valid JSON
        raise ConfigError(
            f"invalid configuration {source}: {exc} (lists and tables are given as JSON, "
            """e.g. PIEZO_ILC_ZENOH__LISTEN='["tcp/127.0.0.1:7448"]')"""
        ) from exc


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
