"""A small synchronous Zenoh client for operator tools (the CLI, scripts, tests).

Every call returns a payload model or raises a :class:`ZenohApiError` subclass that
says why (unreachable daemon, unknown actuator, no reply, malformed reply, replies from
more than one node). A command the daemon refuses is *not* an exception: it is a
``CommandReply`` with ``ok=False`` and the daemon's reason.

What arrives is not trusted beyond what the access-control configuration guarantees:
every query collects all replies and refuses them when more than one Zenoh node
answered; a payload must name the actuator of the key it came under (the key decides,
and a payload that disagrees is dropped as malformed); text meant for a terminal goes
through :func:`piezo_ilc.service.zenoh_api.untrusted.printable`.
"""

from __future__ import annotations

from collections.abc import Callable, Sequence
from types import TracebackType
from typing import TypeVar

import zenoh
from pydantic import BaseModel, ValidationError

from piezo_ilc.service.api.models import (
    CommandName,
    CommandReply,
    ErrorReply,
    HistoryReply,
    JogParams,
    MoveParams,
    SchemaVersionMismatch,
    SetParams,
    StatusPayload,
    TelemetryPayload,
    TrialPayload,
    WaveformPayload,
    check_schema_version,
)
from piezo_ilc.service.config_files import describe_validation_error
from piezo_ilc.service.zenoh_api.errors import (
    ConflictingReplies,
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
URGENT_PRIORITY = zenoh.Priority.REAL_TIME  # the e-stop's query and reply: ahead of all else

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
        check_schema_version(data, model.__name__)
        return model.model_validate_json(data)
    except SchemaVersionMismatch as exc:
        raise MalformedReply(f"{where}: {exc}") from exc
    except ValidationError as exc:
        problems = describe_validation_error(exc, model.__name__)
        more = f" (and {len(problems) - 1} more)" if len(problems) > 1 else ""
        raise MalformedReply(f"{where}: not a valid {model.__name__}: {problems[0]}{more}") from exc


def _responder(reply: zenoh.Reply) -> str:
    replier = reply.replier_id
    return "unknown" if replier is None else str(replier.zid)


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
        names = []
        for key in self._alive_keys(self.keys.all_of("alive")):
            try:
                names.append(self.keys.actuator_of(key))
            except ValueError:  # a token outside the layout: not an actuator
                continue
        return names

    def daemons(self) -> list[str]:
        """Zenoh ids of the running daemons."""
        keys = self._alive_keys(f"{self.keys.prefix}/{DAEMON_CHUNK}/*")
        return [k.rsplit("/", 1)[-1] for k in keys]

    def require_actuator(self, actuator: str) -> None:
        """Raise UnknownActuator unless a daemon announces ``actuator``."""
        known = self.actuators()
        if actuator not in known:
            raise UnknownActuator(actuator, known)

    def watch_liveliness(self, on_change: Callable[[str, bool], None]) -> None:
        """Call ``on_change(actuator, alive)`` (on a Zenoh thread) for every actuator token
        already declared and each one that appears or goes later."""

        def on_sample(sample: zenoh.Sample) -> None:
            try:
                actuator = self.keys.actuator_of(str(sample.key_expr))
            except ValueError:
                return
            on_change(actuator, sample.kind == zenoh.SampleKind.PUT)

        self._subscribers.append(
            self.session.liveliness().declare_subscriber(
                self.keys.all_of("alive"), on_sample, history=True
            )
        )

    # -- queries ------------------------------------------------------------------------

    def _get_one(
        self,
        selector: str,
        expected_key: str,
        model: type[Model],
        timeout_s: float,
        payload: bytes | None = None,
        urgent: bool = False,
    ) -> Model:
        """The one reply to ``selector``; every reply is collected before one is trusted.

        ``urgent`` sends the query at Zenoh's real-time priority, unbatched, so it
        overtakes what this session has queued (the e-stop).
        """
        replies = list(
            self.session.get(
                selector,
                payload=payload,
                encoding=zenoh.Encoding.APPLICATION_JSON if payload is not None else None,
                timeout=timeout_s,
                consolidation=zenoh.ConsolidationMode.NONE,
                priority=URGENT_PRIORITY if urgent else None,
                express=urgent,
            )
        )
        responders = sorted({_responder(r) for r in replies})
        if len(responders) > 1:
            raise ConflictingReplies(selector, responders)
        for reply in replies:
            if reply.ok is not None:
                key = str(reply.ok.key_expr)
                if key != expected_key:
                    raise MalformedReply(f"{selector}: a reply came on {key}, not {expected_key}")
                return parse_payload(model, reply.ok.payload.to_bytes(), selector)
            if reply.err is not None:
                error = parse_payload(ErrorReply, reply.err.payload.to_bytes(), selector)
                raise QueryRefused(error.reason)
        raise NoReply(f"no reply to {selector} within {timeout_s:g} s")

    @staticmethod
    def _same_actuator(payload: Model, actuator: str, where: str) -> Model:
        named = getattr(payload, "actuator", actuator)
        if named != actuator:
            raise MalformedReply(f"{where}: the reply names actuator {named!r}, not {actuator!r}")
        return payload

    def command(
        self,
        actuator: str,
        name: str,
        params: SetParams | MoveParams | JogParams | None = None,
    ) -> CommandReply:
        """Send one operator command; the reply says ok or the daemon's reason."""
        payload = params.model_dump_json(exclude_none=True).encode() if params else None
        return self._command(actuator, name, payload)

    def command_raw(self, actuator: str, name: str, payload: bytes) -> CommandReply:
        """Send a command with an arbitrary payload (the daemon validates it)."""
        return self._command(actuator, name, payload)

    def _command(self, actuator: str, name: str, payload: bytes | None) -> CommandReply:
        key = self.keys.command(actuator, name)
        urgent = name == CommandName.ESTOP.value
        if not urgent:
            self.require_actuator(actuator)
        # The e-stop is sent first, ahead of everything else this session has queued, and
        # only explained by the liveliness look-up when nobody answered.
        try:
            reply = self._get_one(
                key, key, CommandReply, self.command_timeout_s, payload, urgent=urgent
            )
        except NoReply as exc:
            if urgent:
                self.require_actuator(actuator)
            raise NoReply(
                f"{exc} (the daemon is busy, or this identity may not send commands: "
                "an access-controlled daemon shows cmd/* to operators only)"
            ) from exc
        return self._same_actuator(reply, actuator, key)

    def status(self, actuator: str) -> StatusPayload:
        self.require_actuator(actuator)
        key = self.keys.status(actuator)
        return self._same_actuator(
            self._get_one(key, key, StatusPayload, READ_TIMEOUT_S), actuator, key
        )

    def waveform(self, actuator: str) -> WaveformPayload:
        self.require_actuator(actuator)
        key = self.keys.waveform(actuator)
        return self._same_actuator(
            self._get_one(key, key, WaveformPayload, READ_TIMEOUT_S), actuator, key
        )

    def history(self, actuator: str, limit: int | None = None) -> HistoryReply:
        self.require_actuator(actuator)
        key = self.keys.history(actuator)
        selector = key if limit is None else f"{key}?limit={limit}"
        return self._same_actuator(
            self._get_one(selector, key, HistoryReply, READ_TIMEOUT_S), actuator, key
        )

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
        validate, or whose payload names another actuator than its key, goes to
        ``on_malformed`` (key, error) and is otherwise dropped.
        """
        if topic not in TOPIC_MODELS:
            raise ValueError(f"unknown topic {topic!r} (known: {', '.join(TOPIC_MODELS)})")
        model = TOPIC_MODELS[topic]
        key = f"{self.keys.prefix}/{actuator}/{topic}"

        def on_sample(sample: zenoh.Sample) -> None:
            where = str(sample.key_expr)
            try:
                from_key = self.keys.actuator_of(where)
                payload = parse_payload(model, sample.payload.to_bytes(), where)
                self._same_actuator(payload, from_key, where)
            except (MalformedReply, ValueError) as exc:
                if on_malformed is not None:
                    on_malformed(where, MalformedReply(str(exc)))
                return
            on_payload(payload)

        self._subscribers.append(self.session.declare_subscriber(key, on_sample))
