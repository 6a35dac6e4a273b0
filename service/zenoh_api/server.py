"""The daemon's Zenoh surface: publisher, command and read queryables, liveliness tokens.

Zenoh calls the queryable callbacks on its own threads. A callback only copies what it
needs out of the query and hands it to the event loop (``call_soon_threadsafe``); the
answer is computed there by a task the surface owns, which replies and then finalises
the query. An axis is only ever touched from the event loop.
"""

from __future__ import annotations

import asyncio
import contextlib
import logging
from collections.abc import Mapping
from typing import Protocol

import zenoh
from pydantic import BaseModel, ValidationError

from piezo_ilc.service.api.models import (
    MOTION_COMMANDS,
    AxisState,
    CommandName,
    CommandReply,
    ErrorReply,
    HistoryEntry,
    HistoryReply,
    JogParams,
    MoveParams,
    SetParams,
    StatusPayload,
)
from piezo_ilc.service.config_files import describe_validation_error
from piezo_ilc.service.errors import CommandRejected
from piezo_ilc.service.observer import DaemonObserver
from piezo_ilc.service.zenoh_api.keys import KeySpace, check_actuator_name
from piezo_ilc.service.zenoh_api.publisher import ZenohPublisher
from piezo_ilc.service.zenoh_api.session import SessionRole, open_session
from piezo_ilc.service.zenoh_api.settings import CommandAccess, ZenohSettings

log = logging.getLogger("piezo_ilc.zenoh")

DEFAULT_HISTORY_LIMIT = 50  # trials a `history` query returns without ?limit=
MAX_HISTORY_LIMIT = 10_000  # a bound so one query cannot ask for the whole ledger at once
IN_FLIGHT_GRACE_S = 2.0  # at close, a command already running gets this long to finish


class OperatedAxis(Protocol):
    """What the surface needs of an axis (``service.axis.Axis`` implements it)."""

    name: str

    @property
    def state(self) -> AxisState: ...

    def status(self) -> StatusPayload: ...

    def history(self, limit: int = ...) -> list[HistoryEntry]: ...

    async def start(self) -> None: ...

    async def stop(self) -> None: ...

    async def pause(self) -> None: ...

    async def resume(self) -> None: ...

    async def abort(self) -> None: ...

    async def estop(self) -> None: ...

    async def set_params(self, params: SetParams) -> None: ...

    async def move(self, params: MoveParams) -> None: ...

    async def jog(self, params: JogParams) -> None: ...

    async def hold(self) -> None: ...

    async def zero(self) -> None: ...


# Commands with a JSON object of arguments: the model that validates it.
ARGUMENTS: dict[CommandName, type[SetParams] | type[MoveParams] | type[JogParams]] = {
    CommandName.SET: SetParams,
    CommandName.MOVE: MoveParams,
    CommandName.JOG: JogParams,
}


class ObservedDaemon(Protocol):
    """What ``attach`` needs of the daemon (``service.daemon.Daemon`` implements it)."""

    @property
    def axes(self) -> Mapping[str, OperatedAxis]: ...

    def add_observer(self, observer: DaemonObserver) -> None: ...

    def remove_observer(self, observer: DaemonObserver) -> None: ...


def _is_concrete(chunk: str) -> bool:
    """A key chunk without Zenoh wildcards (``*``, ``**``, ``$*``)."""
    return "*" not in chunk and "$" not in chunk


class OperatorSurface:
    """Everything the daemon shows on Zenoh; ``start()`` then ``close()`` (idempotent)."""

    def __init__(
        self,
        axes: Mapping[str, OperatedAxis],
        settings: ZenohSettings,
        session: zenoh.Session | None = None,
    ) -> None:
        for name in axes:
            check_actuator_name(name)
        self._axes = axes
        self._settings = settings
        self._keys = KeySpace(settings.prefix)
        self._session = session
        self._owns_session = session is None
        self._publisher: ZenohPublisher | None = None
        self._declared: list[zenoh.Queryable[None] | zenoh.LivelinessToken] = []
        self._tasks: set[asyncio.Task[None]] = set()
        self._loop: asyncio.AbstractEventLoop | None = None
        self._closing = False
        self.daemon_id = ""

    @property
    def publisher(self) -> ZenohPublisher:
        if self._publisher is None:
            raise RuntimeError("the operator surface is not started")
        return self._publisher

    @property
    def keys(self) -> KeySpace:
        return self._keys

    async def start(self) -> None:
        """Open the session (unless given), declare queryables, then liveliness tokens."""
        if self._publisher is not None:
            return
        self._loop = asyncio.get_running_loop()
        if self._session is None:
            self._session = await asyncio.to_thread(
                open_session, self._settings, SessionRole.DAEMON
            )
        session = self._session
        self.daemon_id = str(session.zid())
        self._publisher = ZenohPublisher(session, self._keys)
        self._publisher.start()
        for name in self._axes:
            if self._settings.commands is not CommandAccess.DISABLED:
                self._declare(self._keys.commands(name), name, "command")
            self._declare(self._keys.history(name), name, "history")
            self._declare(self._keys.status(name), name, "status")
            self._declare(self._keys.waveform(name), name, "waveform")
        # Tokens last: a client that sees an actuator alive can already query it.
        liveliness = session.liveliness()
        self._declared.append(liveliness.declare_token(self._keys.daemon_alive(self.daemon_id)))
        for name in self._axes:
            self._declared.append(liveliness.declare_token(self._keys.alive(name)))
        for axis in self._axes.values():
            self._publisher.on_status(axis.status())
        log.info(
            "zenoh surface up daemon=%s listen=%s prefix=%s commands=%s",
            self.daemon_id,
            self._settings.listen,
            self._settings.prefix,
            self._settings.commands.value,
        )

    async def close(self) -> None:
        """Undeclare, finish or cancel pending answers, flush, close the session."""
        if self._closing:
            return
        self._closing = True
        declared, self._declared = self._declared, []
        for entity in declared:
            with contextlib.suppress(zenoh.ZError):
                entity.undeclare()  # type: ignore[no-untyped-call]
        tasks = list(self._tasks)
        if tasks:
            # Cancelling an axis command half-way is a last resort: give it a moment first.
            _, pending = await asyncio.wait(tasks, timeout=IN_FLIGHT_GRACE_S)
            for task in pending:
                task.cancel()
            await asyncio.gather(*tasks, return_exceptions=True)
        if self._publisher is not None:
            await asyncio.to_thread(self._publisher.close)
        if self._owns_session and self._session is not None:
            session, self._session = self._session, None
            await asyncio.to_thread(session.close)

    # -- queries: Zenoh thread side ---------------------------------------------------

    def _declare(self, key: str, actuator: str, kind: str) -> None:
        assert self._session is not None

        def on_query(query: zenoh.Query) -> None:
            self._on_query(query, actuator, kind)

        self._declared.append(self._session.declare_queryable(key, on_query))

    def _on_query(self, query: zenoh.Query, actuator: str, kind: str) -> None:
        """Runs on a Zenoh thread: hand the query to the event loop, never touch an axis."""
        loop = self._loop
        if loop is None or self._closing:
            self._reply_now(query, actuator, kind, "the daemon is shutting down")
            return
        try:
            loop.call_soon_threadsafe(self._spawn, query, actuator, kind)
        except RuntimeError:  # the loop is closed: the daemon is gone
            self._reply_now(query, actuator, kind, "the daemon is shutting down")

    def _reply_now(self, query: zenoh.Query, actuator: str, kind: str, reason: str) -> None:
        with contextlib.suppress(zenoh.ZError):
            if kind == "command":
                reply: BaseModel = CommandReply(
                    ok=False,
                    command=str(query.key_expr).rsplit("/", 1)[-1],
                    actuator=actuator,
                    reason=reason,
                )
                query.reply(self._reply_key(query, actuator, kind), reply.model_dump_json())
            else:
                error = ErrorReply(query=str(query.selector), reason=reason)
                query.reply_err(error.model_dump_json())
            query.drop()  # type: ignore[no-untyped-call]

    # -- queries: event loop side -----------------------------------------------------

    def _spawn(self, query: zenoh.Query, actuator: str, kind: str) -> None:
        if self._closing:
            self._reply_now(query, actuator, kind, "the daemon is shutting down")
            return
        task = asyncio.get_running_loop().create_task(
            self._answer(query, actuator, kind), name=f"zenoh-{kind}-{actuator}"
        )
        self._tasks.add(task)
        task.add_done_callback(self._tasks.discard)

    def _reply_key(self, query: zenoh.Query, actuator: str, kind: str) -> str:
        """A concrete key inside the query's: replies name the actuator they come from."""
        if kind != "command":
            return f"{self._keys.prefix}/{actuator}/{kind}"
        name = str(query.key_expr).rsplit("/", 1)[-1]
        return self._keys.command(actuator, name if _is_concrete(name) else "invalid")

    async def _answer(self, query: zenoh.Query, actuator: str, kind: str) -> None:
        key = str(query.key_expr)
        reply_key = self._reply_key(query, actuator, kind)
        try:
            if kind == "command":
                data = query.payload.to_bytes() if query.payload is not None else b""
                name = key.rsplit("/", 1)[-1]
                if key != self._keys.command(actuator, name):
                    # `piezo/*/cmd/start` would start every actuator at once: refuse.
                    reply = CommandReply(
                        ok=False,
                        command=name,
                        actuator=actuator,
                        state=self._axes[actuator].state,
                        reason="commands need an explicit key "
                        f"{self._keys.command(actuator, '<name>')} without wildcards, got {key}",
                    )
                else:
                    reply = await self._command(actuator, name, data)
                query.reply(reply_key, reply.model_dump_json())
            else:
                answer = await self._read(actuator, kind, query.parameters)
                if isinstance(answer, ErrorReply):
                    query.reply_err(answer.model_dump_json())
                else:
                    query.reply(reply_key, answer.model_dump_json())
        except asyncio.CancelledError:
            self._reply_now(query, actuator, kind, "the daemon is shutting down")
            raise
        except zenoh.ZError as exc:  # the querier went away or the session closed
            log.warning("zenoh reply on %s failed: %s", key, exc)
        finally:
            with contextlib.suppress(zenoh.ZError):
                query.drop()  # type: ignore[no-untyped-call]

    async def _command(self, actuator: str, name: str, data: bytes) -> CommandReply:
        axis = self._axes[actuator]

        def refused(reason: str) -> CommandReply:
            return CommandReply(
                ok=False, command=name, actuator=actuator, reason=reason, state=axis.state
            )

        try:
            command = CommandName(name)
        except ValueError:
            known = ", ".join(c.value for c in CommandName)
            return refused(f"unknown command {name!r} (known: {known})")
        if self._settings.commands is CommandAccess.READ_ONLY:
            return refused(f"{name} refused: this daemon is a read-only deployment")
        params: SetParams | MoveParams | JogParams | None = None
        model = ARGUMENTS.get(command)
        if model is not None:
            try:
                params = model.model_validate_json(data or b"{}")
            except ValidationError as exc:
                problems = "; ".join(describe_validation_error(exc, "arguments"))
                return refused(f"invalid arguments for {name}: {problems}")
        elif command in MOTION_COMMANDS and data.strip() not in (b"", b"{}", b"null"):
            return refused(f"{name} takes no arguments, got {data[:80]!r}")
        try:
            if isinstance(params, SetParams):
                await axis.set_params(params)
            elif isinstance(params, MoveParams):
                await axis.move(params)
            elif isinstance(params, JogParams):
                await axis.jog(params)
            else:
                await getattr(axis, command.value)()
        except CommandRejected as exc:
            return refused(exc.reason)
        except Exception as exc:  # an axis bug must not take the surface down
            log.exception("axis=%s command %s failed", actuator, name)
            return refused(f"internal error: {type(exc).__name__}: {exc}")
        log.info("axis=%s command %s accepted (state %s)", actuator, name, axis.state.value)
        return CommandReply(ok=True, command=name, actuator=actuator, state=axis.state)

    async def _read(self, actuator: str, kind: str, parameters: zenoh.Parameters) -> BaseModel:
        axis = self._axes[actuator]
        query_text = f"{self._keys.prefix}/{actuator}/{kind}"
        if kind == "status":
            return axis.status()
        if kind == "waveform":
            latest = self.publisher.latest_waveform(actuator)
            if latest is None:
                return ErrorReply(query=query_text, reason=f"{actuator} has no tables yet")
            return latest
        text = parameters.get("limit", None)
        try:
            limit = DEFAULT_HISTORY_LIMIT if text is None else int(text)
        except ValueError:
            return ErrorReply(query=query_text, reason=f"limit must be an integer, got {text!r}")
        if not 1 <= limit <= MAX_HISTORY_LIMIT:
            return ErrorReply(
                query=query_text, reason=f"limit must be within 1…{MAX_HISTORY_LIMIT}, got {limit}"
            )
        try:
            # The ledger is thread-safe; a long history must not hold the event loop.
            trials = await asyncio.to_thread(axis.history, limit)
        except (CommandRejected, ValueError, RuntimeError) as exc:
            return ErrorReply(query=query_text, reason=f"history unavailable: {exc}")
        return HistoryReply(actuator=actuator, trials=trials)


async def attach(daemon: ObservedDaemon, settings: ZenohSettings) -> OperatorSurface:
    """Start the surface for a started daemon and register its publisher as an observer.

    Returns an object whose ``close()`` (idempotent) detaches and shuts everything down.
    """
    surface = _AttachedSurface(daemon, settings)
    await surface.start()
    return surface


class _AttachedSurface(OperatorSurface):
    def __init__(self, daemon: ObservedDaemon, settings: ZenohSettings) -> None:
        super().__init__(daemon.axes, settings)
        self._daemon = daemon

    async def start(self) -> None:
        await super().start()
        self._daemon.add_observer(self.publisher)

    async def close(self) -> None:
        if self._publisher is not None:
            self._daemon.remove_observer(self._publisher)
        await super().close()


__all__ = ["OperatedAxis", "OperatorSurface", "attach"]
