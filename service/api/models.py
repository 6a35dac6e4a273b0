"""Pydantic payload models shared by the daemon, the Zenoh layer and the CLI.

Every payload travels as JSON. The JSON Schemas are exported to ``docs/schemas/``
(``piezo-ilc schemas``) and checked against these models in the tests.
"""

from __future__ import annotations

from enum import StrEnum
from typing import Annotated

from pydantic import BaseModel, ConfigDict, Field, model_validator

MAX_STEP_FREQUENCY_HZ = 100.0
"""Upper bound of a commanded f_alpha [Hz]; the paper's experiments stay within 1…21 Hz."""


class _Payload(BaseModel):
    model_config = ConfigDict(extra="forbid", frozen=True)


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


class StatusPayload(_Payload):
    """`piezo/<actuator>/status`, a few times a second."""

    actuator: str
    state: AxisState
    campaign_id: int | None = None
    trial_index: int | None = Field(None, description="trial within the campaign, from 0")
    trial_count: int | None = None
    trial_progress: float = Field(0.0, ge=0.0, le=1.0, description="fraction of the trial done")
    iteration: int = Field(0, description="learned-state iteration j")
    step_frequency_hz: float = 0.0
    alpha_rad: float = 0.0
    position_m: float = 0.0
    target_position_m: float | None = Field(
        None, description="where the position loop takes the mover (operation only)"
    )
    in_position: bool = Field(
        False, description="within the position tolerance of the target for the hold time"
    )
    faults: list[str] = Field(default_factory=list)
    reason: str | None = Field(None, description="why the axis is paused, faulted or stopped")
    time_unix_s: float


class TrialMetricsPayload(_Payload):
    """Metrics of one trial, computed on the error before the update."""

    rms_error_m: float
    rms_trend_deviation_m: float
    slope: float = Field(description="best straight line of the error in alpha [m/rad]")
    max_abs_error_m: float
    sample_count: int
    alpha_coverage_rad: float


class TrialPayload(_Payload):
    """`piezo/<actuator>/trial`, one per finished trial (or operation window)."""

    actuator: str
    campaign_id: int | None = Field(description="None for an operation window")
    kind: str = Field("campaign", description="campaign (a planned trial) or operation")
    trial_index: int
    iteration: int
    profile: str = Field(description="human-readable f_alpha profile")
    mean_step_frequency_hz: float
    samples_received: int
    samples_lost: int
    metrics: TrialMetricsPayload | None
    update_applied: bool
    reason: str | None = Field(None, description="why the update was not applied")
    time_unix_s: float


class WaveformPayload(_Payload):
    """`piezo/<actuator>/waveform`: the learned parameters behind the active tables."""

    actuator: str
    iteration: int
    table_crc32: int
    table_length: int
    bank: int
    theta: list[float]
    basis: list[str] = Field(description="basis families, in theta order")
    limited: bool = Field(False, description="a correction was limited to the voltage range")


class TelemetryPayload(_Payload):
    """`piezo/<actuator>/telemetry`: decimated live samples."""

    actuator: str
    time_s: list[float]
    alpha_rad: list[float]
    position_m: list[float]
    error_m: list[float]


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

    ok: bool
    command: str
    actuator: str
    reason: str | None = None
    state: AxisState | None = None


StepFrequency = Annotated[float, Field(gt=0.0, le=MAX_STEP_FREQUENCY_HZ)]


class ErrorReply(_Payload):
    """Error reply (Zenoh ``reply_err``) of a read query that cannot be answered."""

    query: str
    reason: str


class SetParams(_Payload):
    """Arguments of the `set` command; each field optional, each bounded, at least one given.

    NaN and infinity are refused outright: an operator typo must not reach the learner.
    """

    model_config = ConfigDict(extra="forbid", frozen=True, allow_inf_nan=False)

    learning_gain: float | None = Field(
        None, gt=0.0, description="gamma [V/m], checked against 2/c_hat by the axis"
    )
    cycles_per_trial: int | None = Field(None, ge=1, le=10_000)
    step_frequencies_hz: list[StepFrequency] | None = Field(
        None, min_length=1, max_length=1000, description="f_alpha of successive trials [Hz]"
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

    model_config = ConfigDict(extra="forbid", frozen=True, allow_inf_nan=False)

    position_m: float = Field(description="target position [m] in the board's reference")
    max_step_frequency_hz: StepFrequency | None = Field(
        None, description="|f_alpha| bound of this move [Hz]; default the configured one"
    )


class JogParams(_Payload):
    """Arguments of `jog`: walk at a velocity until hold, stop or the soft limit."""

    model_config = ConfigDict(extra="forbid", frozen=True, allow_inf_nan=False)

    velocity_m_per_s: float = Field(description="signed velocity [m/s], not zero")

    @model_validator(mode="after")
    def _moving(self) -> JogParams:
        if self.velocity_m_per_s == 0.0:
            raise ValueError("jog needs a non-zero velocity_m_per_s (use hold to stand still)")
        return self


class HistoryEntry(_Payload):
    """One finished trial (or operation window) as the ledger recorded it."""

    campaign_id: int | None
    kind: str = Field("campaign", description="campaign (a planned trial) or operation")
    trial_index: int
    iteration: int
    profile: str
    mean_step_frequency_hz: float
    samples_received: int
    samples_lost: int
    metrics: TrialMetricsPayload | None
    update_applied: bool
    reason: str | None
    time_unix_s: float


class HistoryReply(_Payload):
    """`piezo/<actuator>/history?limit=N`: the latest trials from the ledger, oldest first."""

    actuator: str
    trials: list[HistoryEntry]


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
    import json

    return {
        f"{model.__name__}.json": json.dumps(model.model_json_schema(), indent=2, sort_keys=True)
        + "\n"
        for model in ALL_PAYLOADS
    }
