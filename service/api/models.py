"""Pydantic payload models shared by the daemon, the Zenoh layer and the CLI.

Every payload travels as JSON (Zenoh encoding ``application/json``, puts and replies
alike) and carries ``schema_version``. The JSON Schemas are exported to
``docs/schemas/`` (``piezo-ilc schemas``) with a description of every field, and are
checked against these models in the tests.

Schema versions: one integer for the whole set of payloads, :data:`SCHEMA_VERSION`.
It is raised on every change a reader could misread: a field added, removed or renamed,
a unit or a reference point changed. A reader refuses a payload of another version with
a message naming both (:func:`check_schema_version`), rather than guessing.
"""

from __future__ import annotations

import json
import time
import uuid
from enum import StrEnum
from typing import Annotated, Any, Final, Literal

from pydantic import AfterValidator, BaseModel, ConfigDict, Field, model_validator

from piezo_ilc.service.trial_numbers import trial_number

SCHEMA_VERSION: Final = 3
"""Version of the payload schemas (1: the unversioned payloads before it was added; 3:
``trial_number`` and the daemon run's ``daemon_run_id``/``daemon_started_unix_s``)."""

DAEMON_RUN_ID: Final = uuid.uuid4().hex[:12]
"""This process's run id: a daemon stamps it on its status and trial payloads (their
default) so that a viewer tells a restarted daemon's trials from an earlier run's."""
DAEMON_STARTED_UNIX_S: Final = time.time()
"""When this process loaded the payload models (a daemon: when it started) [s, UTC]."""

MAX_STEP_FREQUENCY_HZ = 100.0
"""Upper bound of a commanded f_alpha [Hz]; the paper's experiments stay within 1…21 Hz."""

MIN_MOTION_STEP_FREQUENCY_HZ = 1.0
"""Lower bound of a motion's |f_alpha| bound [Hz] (a move's ``max_step_frequency_hz``, a
jog's speed in cycles per second): the paper's slowest, where the learned tables hold, and
fast enough that a move across any travel ends in bounded time (1 mm ≈ 530 cycles ≈ 9 min
at 1 Hz). Below it a subnormal bound (5e-324 Hz) planned a cruise of infinite duration."""

MIN_STEP_RATE_HZ_PER_S = 1.0
"""Lower bound of a trajectory's |df_alpha/dt| bounds (the ramp's and the landing's)
[Hz/s]: a brake from the protocol's 100 Hz ends within 100 s."""

MIN_JOG_SPEED_M_PER_S = 1e-9
MAX_JOG_SPEED_M_PER_S = 1.0
"""|velocity| range a jog payload may carry [m/s]: finite and physical whatever the
actuator's step size; the axis checks the speed's step frequency against
[MIN_MOTION_STEP_FREQUENCY_HZ, operation.max_step_frequency_hz] with its κ."""

SchemaVersion = Annotated[
    Literal[3],
    Field(
        description="version of the piezo-ilc payload schemas; a reader refuses another "
        "version instead of guessing (docs/operator.md, 'Payloads')"
    ),
]


class SchemaVersionMismatch(ValueError):
    """A payload of another schema version than this piezo-ilc reads."""

    def __init__(self, found: object, model: str) -> None:
        super().__init__(
            f"{model} has schema_version {found!r}, this piezo-ilc reads version "
            f"{SCHEMA_VERSION} (daemon and tools must be the same piezo-ilc release)"
        )
        self.found = found


def check_schema_version(data: bytes | str, model: str) -> None:
    """Raise SchemaVersionMismatch when JSON ``data`` names another schema version.

    Only a well-formed JSON object with a ``schema_version`` other than ours is refused
    here; anything else is left to the model's own validation and its wording.
    """
    try:
        document: Any = json.loads(data)
    except (ValueError, UnicodeDecodeError):
        return
    if isinstance(document, dict) and "schema_version" in document:
        found = document["schema_version"]
        if found != SCHEMA_VERSION or isinstance(found, bool):
            raise SchemaVersionMismatch(found, model)


class _Payload(BaseModel):
    model_config = ConfigDict(extra="forbid", frozen=True)


def _with_trial_number(data: Any) -> Any:
    """Fill ``trial_number`` from ``trial_index`` (the one conversion, trial_numbers.py)."""
    if isinstance(data, dict) and data.get("trial_number") is None:
        index = data.get("trial_index")
        if isinstance(index, int) and not isinstance(index, bool):
            return {**data, "trial_number": trial_number(index)}
    return data


def _check_trial_number(index: int | None, number: int | None) -> None:
    if index is not None and number != trial_number(index):
        raise ValueError(f"trial_number {number} is not trial_index {index} + 1")


class _DaemonRun(_Payload):
    """Which daemon run published a live payload (not stored in the ledger)."""

    daemon_run_id: str = Field(
        default_factory=lambda: DAEMON_RUN_ID,
        description="random id of the daemon process that published this, made at its "
        "start: a restarted daemon has another (viewers keep the runs apart)",
    )
    daemon_started_unix_s: float = Field(
        default_factory=lambda: DAEMON_STARTED_UNIX_S,
        description="when that daemon process started [s since 1970 UTC]",
    )


class AxisState(StrEnum):
    """Lifecycle of one actuator axis."""

    IDLE = "idle"
    CONNECTING = "connecting"
    UPLOADING = "uploading"
    RUNNING = "running"  # a trial is under way
    LEARNING = "learning"
    PAUSED = "paused"
    FAULT = "fault"
    STOPPED = "stopped"
    MOVING = "moving"  # operation: a move's trajectory is under way
    JOGGING = "jogging"  # operation: walking at a velocity (up to the soft limit)
    HOLDING = "holding"  # operation: the position loop holds a target


ActuatorName = Annotated[
    str,
    Field(
        description="actuator name, the same as the key chunk the payload is published "
        "under (readers take the actuator from the key and refuse a payload naming another)"
    ),
]
UnixTime = Annotated[
    float,
    Field(description="the daemon's wall clock when the payload was made [s since 1970 UTC]"),
]


class StatusPayload(_DaemonRun):
    """`piezo/<actuator>/status`: a few times a second and on each state change."""

    schema_version: SchemaVersion = SCHEMA_VERSION
    actuator: ActuatorName
    state: AxisState = Field(description="lifecycle state of the axis")
    campaign_id: int | None = Field(
        None, description="ledger id of the current (or last unfinished) campaign"
    )
    trial_index: int | None = Field(None, description="trial within the campaign, from 0")
    trial_number: int | None = Field(
        None, description="the current trial as people count it, from 1 (trial_index + 1): "
        "the number the console, status, history, watch and the report show"
    )
    trial_count: int | None = Field(None, description="trials in the campaign")
    trial_progress: float = Field(
        0.0, ge=0.0, le=1.0, description="fraction of the current trial recorded"
    )
    iteration: int = Field(0, description="learned-state iteration j (updates applied so far)")
    step_frequency_hz: float = Field(0.0, description="current commanded f_alpha [Hz]")
    alpha_rad: float = Field(0.0, description="latest commutation angle alpha, unwrapped [rad]")
    position_m: float | None = Field(
        None, description="latest encoder position in the user frame (after zero) [m]; null "
        "while it is not known (the encoder not read yet, or the board restarted since zero)")
    machine_position_m: float | None = Field(
        None, description="latest encoder position in the machine frame (the board's counts "
        "since power-up; soft limits are fixed in it) [m]; null before it was read")
    min_position_m: float | None = Field(
        None, description="the lower soft limit in the user frame [m] (null: position unknown)")
    max_position_m: float | None = Field(
        None, description="the upper soft limit in the user frame [m] (null: position unknown)")
    target_position_m: float | None = Field(
        None, description="where the position loop takes the mover (operation only), user "
        "frame [m]"
    )
    in_position: bool = Field(
        False, description="within the position tolerance of the target for the hold time"
    )
    faults: list[str] = Field(
        default_factory=list, description="active faults, axis and board (empty when none)"
    )
    reason: str | None = Field(None, description="why the axis is paused, faulted or stopped")
    time_unix_s: UnixTime

    _number_from_index = model_validator(mode="before")(_with_trial_number)

    @model_validator(mode="after")
    def _numbered(self) -> StatusPayload:
        _check_trial_number(self.trial_index, self.trial_number)
        return self


class TrialMetricsPayload(_Payload):
    """Metrics of one trial, computed on the error before the update (docs/learning.md)."""

    rms_error_m: float = Field(
        description="RMS of the error e between kappa*alpha and the position y over the trial "
        "(its reference point: docs/learning.md) [m]"
    )
    rms_trend_deviation_m: float = Field(
        description="RMS of e_td, the error minus its best straight line in alpha [m]"
    )
    slope: float = Field(description="best straight line of the error in alpha [m/rad]")
    max_abs_error_m: float = Field(description="largest |e| in the trial [m]")
    sample_count: int = Field(description="samples the metrics were computed on")
    alpha_coverage_rad: float = Field(description="alpha travelled during the trial [rad]")


class _FinishedTrial(_Payload):
    """What a finished trial (or operation window) says, live (`trial`) and from the
    ledger (`history`)."""

    campaign_id: int | None = Field(
        description="ledger id of the campaign; null for a window of normal operation"
    )
    kind: str = Field(
        "campaign", description="campaign (a planned trial) or operation (a window of "
        "whole cycles walked in normal operation, learned from)"
    )
    trial_index: int = Field(
        description="trial within the campaign, from 0 (operation: window number)"
    )
    trial_number: int = Field(
        0, description="the trial as people count it, from 1 (trial_index + 1): the number "
        "the console, status, history, watch and the report show"
    )
    iteration: int = Field(description="learned-state iteration the trial ran with")
    profile: str = Field(description="human-readable f_alpha profile")
    mean_step_frequency_hz: float = Field(
        description="mean f_alpha over the trial [Hz] (displays group trials by it)"
    )
    samples_received: int = Field(description="telemetry samples received in the trial")
    samples_lost: int = Field(description="telemetry samples detected missing")
    metrics: TrialMetricsPayload | None = Field(
        description="null when the trial had too few samples to compute them"
    )
    update_applied: bool = Field(description="whether the learning update was applied")
    reason: str | None = Field(None, description="why the update was not applied")

    _number_from_index = model_validator(mode="before")(_with_trial_number)

    @model_validator(mode="after")
    def _numbered(self) -> _FinishedTrial:
        _check_trial_number(self.trial_index, self.trial_number)
        return self


class TrialPayload(_FinishedTrial, _DaemonRun):
    """`piezo/<actuator>/trial`: one per finished trial."""

    schema_version: SchemaVersion = SCHEMA_VERSION
    actuator: ActuatorName
    time_unix_s: UnixTime


class WaveformPayload(_Payload):
    """`piezo/<actuator>/waveform`: the learned parameters behind the active tables."""

    schema_version: SchemaVersion = SCHEMA_VERSION
    actuator: ActuatorName
    iteration: int = Field(description="learned-state iteration of these tables")
    table_crc32: int = Field(description="CRC-32 of the table the board holds (bank below)")
    table_length: int = Field(description="samples per channel over one commutation cycle")
    bank: int = Field(description="table bank of the board the tables are active in")
    theta: list[float] = Field(description="learned parameters, in basis order [V]")
    basis: list[str] = Field(description="basis families, in theta order")
    limited: bool = Field(False, description="a correction was limited to the voltage range")


class TelemetryPayload(_Payload):
    """`piezo/<actuator>/telemetry`: decimated live samples, several per message.

    The four lists have one entry per sample, oldest first.
    """

    schema_version: SchemaVersion = SCHEMA_VERSION
    actuator: ActuatorName
    time_s: list[float] = Field(
        description="board time of each sample: the board's sample counter over its sample "
        "rate [s], counted from the board's start (not wall-clock; differences are exact)"
    )
    alpha_rad: list[float] = Field(description="commutation angle alpha, unwrapped [rad]")
    position_m: list[float] = Field(description="encoder position [m]")
    error_m: list[float] = Field(
        description="tracking error kappa*(alpha - mean alpha) - (y - mean y) of these "
        "samples, offset removed (service.learning.tracking_error) [m]"
    )


class CommandName(StrEnum):
    """Operator commands, one queryable each under `piezo/<actuator>/cmd/<name>`."""

    START = "start"
    STOP = "stop"
    PAUSE = "pause"
    RESUME = "resume"
    ABORT = "abort"
    ESTOP = "estop"
    CLEAR_FAULT = "clear_fault"
    SET = "set"
    MOVE = "move"
    JOG = "jog"
    HOLD = "hold"
    ZERO = "zero"


ARGUMENT_COMMANDS: frozenset[CommandName] = frozenset(
    {CommandName.SET, CommandName.MOVE, CommandName.JOG}
)
"""Commands whose query payload is a JSON object of arguments (SetParams, MoveParams,
JogParams)."""

MOTION_COMMANDS: frozenset[CommandName] = frozenset(CommandName) - ARGUMENT_COMMANDS
"""Commands without arguments (their query payload is empty or ``{}``)."""


class CommandReply(_Payload):
    """Answer to every operator command: ok, or why not."""

    schema_version: SchemaVersion = SCHEMA_VERSION
    ok: bool = Field(description="true when the axis accepted the command")
    command: str = Field(description="the command name as received")
    actuator: ActuatorName
    reason: str | None = Field(None, description="why the command was refused")
    state: AxisState | None = Field(
        None, description="the axis state after the command (null when it was not consulted)"
    )


StepFrequency = Annotated[float, Field(gt=0.0, le=MAX_STEP_FREQUENCY_HZ)]
MotionStepFrequency = Annotated[
    float, Field(ge=MIN_MOTION_STEP_FREQUENCY_HZ, le=MAX_STEP_FREQUENCY_HZ)
]


def _walks(hz: float) -> float:
    if hz == 0.0:
        raise ValueError("a trial's step frequency must be non-zero (its sign is the direction)")
    return hz


# a campaign trial's f_alpha: the sign is the walking direction (negative: backward)
SignedStepFrequency = Annotated[
    float, Field(ge=-MAX_STEP_FREQUENCY_HZ, le=MAX_STEP_FREQUENCY_HZ), AfterValidator(_walks)
]


class ErrorReply(_Payload):
    """Error reply (Zenoh ``reply_err``) of a read query that cannot be answered."""

    schema_version: SchemaVersion = SCHEMA_VERSION
    query: str = Field(description="the query's key expression")
    reason: str = Field(description="why it cannot be answered")


class SetParams(_Payload):
    """Arguments of the `set` command; each field optional, each bounded, at least one given.

    Strict types (a boolean or a string is not a number) and finite values only: an
    operator typo must not reach the learner. ``schema_version`` may be left out.
    """

    model_config = ConfigDict(extra="forbid", frozen=True, allow_inf_nan=False, strict=True)

    schema_version: SchemaVersion = SCHEMA_VERSION
    learning_gain: float | None = Field(
        None, gt=0.0, description="gamma [V/m], checked against 2/c_hat by the axis"
    )
    cycles_per_trial: int | None = Field(
        None, ge=1, le=10_000, description="commutation cycles per trial"
    )
    step_frequencies_hz: list[SignedStepFrequency] | None = Field(
        None, min_length=1, max_length=1000,
        description="f_alpha of successive trials [Hz]; negative walks backward",
    )
    operation_learning: bool | None = Field(
        None, description="learn from the windows of normal operation (on/off)"
    )

    @model_validator(mode="after")
    def _something_to_set(self) -> SetParams:
        if (
            self.learning_gain is None
            and self.cycles_per_trial is None
            and self.step_frequencies_hz is None
            and self.operation_learning is None
        ):
            raise ValueError(
                "set needs at least one of learning_gain, cycles_per_trial, "
                "step_frequencies_hz, operation_learning"
            )
        return self


class MoveParams(_Payload):
    """Arguments of `move`: an absolute position, optionally a lower step-frequency bound."""

    model_config = ConfigDict(extra="forbid", frozen=True, allow_inf_nan=False, strict=True)

    schema_version: SchemaVersion = SCHEMA_VERSION
    position_m: float = Field(description="target position [m] in the board's reference")
    max_step_frequency_hz: MotionStepFrequency | None = Field(
        None,
        description="|f_alpha| bound of this move [Hz], at least 1 Hz (a move must end) and "
        "at most the configured one; default the configured one",
    )


class JogParams(_Payload):
    """Arguments of `jog`: walk at a velocity until hold, stop or the soft limit."""

    model_config = ConfigDict(extra="forbid", frozen=True, allow_inf_nan=False, strict=True)

    schema_version: SchemaVersion = SCHEMA_VERSION
    velocity_m_per_s: float = Field(
        description="signed velocity [m/s], not zero; its step frequency |v|/(2πκ) must lie "
        "within 1 Hz and the configured max_step_frequency_hz",
    )

    @model_validator(mode="after")
    def _moving(self) -> JogParams:
        speed = abs(self.velocity_m_per_s)
        if speed == 0.0:
            raise ValueError("jog needs a non-zero velocity_m_per_s (use hold to stand still)")
        if not (MIN_JOG_SPEED_M_PER_S <= speed <= MAX_JOG_SPEED_M_PER_S):
            raise ValueError(
                f"jog velocity_m_per_s {self.velocity_m_per_s:g} outside "
                f"±[{MIN_JOG_SPEED_M_PER_S:g}, {MAX_JOG_SPEED_M_PER_S:g}] m/s"
            )
        return self


class HistoryEntry(_FinishedTrial):
    """One finished trial (or operation window) as the ledger recorded it."""

    time_unix_s: float = Field(description="when the trial finished [s since 1970 UTC]")


class HistoryReply(_Payload):
    """`piezo/<actuator>/history?limit=N`: the latest trials from the ledger, oldest first."""

    schema_version: SchemaVersion = SCHEMA_VERSION
    actuator: ActuatorName
    trials: list[HistoryEntry] = Field(description="oldest first")


ALL_PAYLOADS: tuple[type[BaseModel], ...] = (
    StatusPayload,
    TrialPayload,
    WaveformPayload,
    TelemetryPayload,
    CommandReply,
    SetParams,
    MoveParams,
    JogParams,
    HistoryReply,
    ErrorReply,
)


def schema_documents() -> dict[str, str]:
    """File name → JSON Schema text of every payload, exactly as `piezo-ilc schemas` writes."""
    return {
        f"{model.__name__}.json": json.dumps(model.model_json_schema(), indent=2, sort_keys=True)
        + "\n"
        for model in ALL_PAYLOADS
    }
