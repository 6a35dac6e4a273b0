"""A small synchronous Zenoh client for operator tools (the CLI, scripts, tests).

Every call returns a payload model or raises a :class:`ZenohApiError` subclass that
says why (unreachable daemon, unknown actuator, no reply, malformed reply). A command
the daemon refuses is *not* an exception: it is a ``CommandReply`` with ``ok=False``
and the daemon's reason.
"""

from __future__ import annotations

from collections.abc import Callable, Sequence
from types import TracebackType
from typing import TypeVar

import zenoh
from pydantic import BaseModel, ValidationError

from piezo_ilc.service.api.models import (
    CommandReply,
    ErrorReply,
    HistoryReply,
    JogParams,
    MoveParams,
    SetParams,
    StatusPayload,
    TelemetryPayload,
    TrialPayload,
    WaveformPayload,
)
from piezo_ilc.service.zenoh_api.errors import (
    MalformedReply,
    NoReply,
    QueryRefused,
    UnknownActuator,
)
from piezo_ilc.service.zenoh_api.keys import DAEMON_CHUNK, KeySpace
from piezo_ilc.service.zenoh_api.session import SessionRole, open_session
from piezo_ilc.service.zenoh_api.settings import ZenohSettings

# start may connect to the board and upload tables before the axis answers.
COMMAND_TIMEOUT_S = 30.0
READ_TIMEOUT_S = 10.0  # status/history: the ledger may be busy with a trial commit
LIVELINESS_TIMEOUT_S = 3.0  # tokens are local routing state; this only covers a slow peer

Model = TypeVar("Model", bound=BaseModel)

TOPIC_MODELS: dict[str, type[BaseModel]] = {
    "status": StatusPayload,
    "trial": TrialPayload,
    "waveform": WaveformPayload,
    "telemetry": TelemetryPayload,
}


def parse_payload(model: type[Model], data: bytes, where: str) -> Model:
    """Validate JSON ``data`` as ``model`` or raise MalformedReply naming ``where``."""
    try:
        return model.model_validate_json(data)
    except ValidationError as exc:
        raise MalformedReply(
            f"{where}: not a valid {model.__name__}: {exc.error_count()} error(s), "
            f"first: {exc.errors()[0]['msg']}"
        ) from exc


class OperatorClient:
    """One Zenoh session towards the daemon(s); use as a context manager."""

    def __init__(
        self,
        settings: ZenohSettings | None = None,
        connect: Sequence[str] | None = None,
        command_timeout_s: float = COMMAND_TIMEOUT_S,
    ) -> None:
        self.settings = settings or ZenohSettings()
        self.keys = KeySpace(self.settings.prefix)
        self.command_timeout_s = command_timeout_s
        self._session: zenoh.Session | None = open_session(
            self.settings, SessionRole.OPERATOR, connect
        )
        self._subscribers: list[zenoh.Subscriber[None]] = []

    def __enter__(self) -> OperatorClient:
        return self

    def __exit__(
        self,
        exc_type: type[BaseException] | None,
        exc: BaseException | None,
        tb: TracebackType | None,
    ) -> None:
        self.close()

    def close(self) -> None:
        """Undeclare subscribers and close the session (idempotent)."""
        session, self._session = self._session, None
        if session is None:
            return
        for subscriber in self._subscribers:
            subscriber.undeclare()  # type: ignore[no-untyped-call]
        self._subscribers.clear()
        session.close()  # type: ignore[no-untyped-call]

    @property
    def session(self) -> zenoh.Session:
        if self._session is None:
            raise RuntimeError("the operator client is closed")
        return self._session

    # -- discovery ----------------------------------------------------------------------

    def _alive_keys(self, key: str) -> list[str]:
        found = []
        for reply in self.session.liveliness().get(key, timeout=LIVELINESS_TIMEOUT_S):
            if reply.ok is not None:
                found.append(str(reply.ok.key_expr))
        return sorted(set(found))

    def actuators(self) -> list[str]:
        """Names of the actuators some running daemon announces."""
        return [self.keys.actuator_of(k) for k in self._alive_keys(self.keys.all_of("alive"))]

    def daemons(self) -> list[str]:
        """Zenoh ids of the running daemons."""
        keys = self._alive_keys(f"{self.keys.prefix}/{DAEMON_CHUNK}/*")
        return [k.rsplit("/", 1)[-1] for k in keys]

    def require_actuator(self, actuator: str) -> None:
        """Raise UnknownActuator unless a daemon announces ``actuator``."""
        known = self.actuators()
        if actuator not in known:
            raise UnknownActuator(actuator, known)

    # -- queries ------------------------------------------------------------------------

    def _get_one(
        self, selector: str, model: type[Model], timeout_s: float, payload: bytes | None = None
    ) -> Model:
        replies = self.session.get(selector, payload=payload, timeout=timeout_s)
        for reply in replies:
            if reply.ok is not None:
                return parse_payload(model, reply.ok.payload.to_bytes(), selector)
            if reply.err is not None:
                error = parse_payload(ErrorReply, reply.err.payload.to_bytes(), selector)
                raise QueryRefused(error.reason)
        raise NoReply(f"no reply to {selector} within {timeout_s:g} s")

    def command(
        self,
        actuator: str,
        name: str,
        params: SetParams | MoveParams | JogParams | None = None,
    ) -> CommandReply:
        """Send one operator command; the reply says ok or the daemon's reason."""
        self.require_actuator(actuator)
        payload = params.model_dump_json(exclude_none=True).encode() if params else None
        return self._get_one(
            self.keys.command(actuator, name), CommandReply, self.command_timeout_s, payload
        )

    def command_raw(self, actuator: str, name: str, payload: bytes) -> CommandReply:
        """Send a command with an arbitrary payload (the daemon validates it)."""
        self.require_actuator(actuator)
        return self._get_one(
            self.keys.command(actuator, name), CommandReply, self.command_timeout_s, payload
        )

    def status(self, actuator: str) -> StatusPayload:
        self.require_actuator(actuator)
        return self._get_one(self.keys.status(actuator), StatusPayload, READ_TIMEOUT_S)

    def waveform(self, actuator: str) -> WaveformPayload:
        self.require_actuator(actuator)
        return self._get_one(self.keys.waveform(actuator), WaveformPayload, READ_TIMEOUT_S)

    def history(self, actuator: str, limit: int | None = None) -> HistoryReply:
        self.require_actuator(actuator)
        selector = self.keys.history(actuator)
        if limit is not None:
            selector += f"?limit={limit}"
        return self._get_one(selector, HistoryReply, READ_TIMEOUT_S)

    # -- subscriptions ------------------------------------------------------------------

    def subscribe(
        self,
        topic: str,
        on_payload: Callable[[BaseModel], None],
        on_malformed: Callable[[str, MalformedReply], None] | None = None,
        actuator: str = "*",
    ) -> None:
        """Call ``on_payload`` (on a Zenoh thread) with each ``topic`` payload.

        ``topic`` is status, trial, waveform or telemetry. A sample that does not
        validate goes to ``on_malformed`` (key, error) and is otherwise dropped.
        """
        if topic not in TOPIC_MODELS:
            raise ValueError(f"unknown topic {topic!r} (known: {', '.join(TOPIC_MODELS)})")
        model = TOPIC_MODELS[topic]
        key = f"{self.keys.prefix}/{actuator}/{topic}"

        def on_sample(sample: zenoh.Sample) -> None:
            where = str(sample.key_expr)
            try:
                payload = parse_payload(model, sample.payload.to_bytes(), where)
            except MalformedReply as exc:
                if on_malformed is not None:
                    on_malformed(where, exc)
                return
            on_payload(payload)

        self._subscribers.append(self.session.declare_subscriber(key, on_sample))
