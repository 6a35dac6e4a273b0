"""The daemon's Zenoh surface: publisher, command and read queryables, liveliness tokens.

Zenoh calls the queryable callbacks on its own threads. A callback only copies what it
needs out of the query and hands it to the event loop (``call_soon_threadsafe``); the
answer is computed there by a task the surface owns, which replies and then finalises
the query. An axis is only ever touched from the event loop.

Commands of one axis run one at a time, in arrival order, from a bounded lane: when
``COMMAND_QUEUE_CAPACITY`` commands are already waiting, the next is refused at once on
the Zenoh thread with the reason. ``cmd/estop`` bypasses the lane and every other queue
of the surface: it is handed to the loop directly and calls ``OperatedAxis.estop`` in a
task of its own, whatever else is queued (``estop_dispatches`` keeps the measured delay).
"""

from __future__ import annotations

import asyncio
import contextlib
import logging
import queue
import threading
import time
from collections import deque
from collections.abc import Callable, Coroutine, Mapping
from dataclasses import dataclass
from typing import Any, Protocol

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

log = logging.getLogger(__name__)

DEFAULT_HISTORY_LIMIT = 50  # trials a `history` query returns without ?limit=
MAX_HISTORY_LIMIT = 10_000  # a bound so one query cannot ask for the whole ledger at once
IN_FLIGHT_GRACE_S = 2.0  # at close, a command already running gets this long to finish
# Commands waiting per axis. An operator never needs more than a few in flight; a flood
# (a script gone wrong, a hostile peer) is refused instead of delaying the next real
# command by minutes.
COMMAND_QUEUE_CAPACITY = 32
# Read queries (status, waveform, history) answered at once; more are refused as busy.
READS_IN_FLIGHT_MAX = 64
REFUSALS_QUEUED_MAX = 4096  # 'lane full' replies waiting for the refusal thread
REFUSALS_JOIN_TIMEOUT_S = 5.0  # close() waits this long for the last refusals to leave
ESTOP_DISPATCHES_KEPT = 64  # the newest e-stop dispatch delays kept for tests and status
JSON = zenoh.Encoding.APPLICATION_JSON


class OperatedAxis(Protocol):
    """What the surface needs of an axis (``service.axis.Axis`` implements it).

    Every member is called on the daemon's event loop. The surface runs the commands of
    one axis one at a time except ``estop``, which it may call while another command
    of the same axis is still running.
    """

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

    def estop_frame_now(self) -> None:
        """The ESTOP frame on the bus now, from any thread (the Zenoh thread's first act)."""
        ...

    async def estop(self) -> None:
        """Emergency stop, lock-free and immediate; always accepted.

        Called at any time, also while another command of this axis is running. It must
        not wait on the axis's command lock, a command queue, the learner or the ledger:
        its first step, before any other ``await``, sends the board's ESTOP. Cancelling
        the campaign task and the state change to ``fault`` may follow. It does not
        raise ``CommandRejected``.
        """
        ...

    async def clear_fault(self) -> None:
        """Clear the board's latched faults, its e-stop included (the operator's word)."""
        ...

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


@dataclass(frozen=True)
class EstopDispatch:
    """How long one e-stop took from the query's arrival to the call of ``axis.estop``."""

    actuator: str
    arrived_s: float  # time.perf_counter() in the Zenoh callback
    called_s: float  # time.perf_counter() right before ``axis.estop()`` was awaited

    @property
    def delay_s(self) -> float:
        return self.called_s - self.arrived_s


def _is_concrete(chunk: str) -> bool:
    """A key chunk without Zenoh wildcards (``*``, ``**``, ``$*``)."""
    return "*" not in chunk and "$" not in chunk


class _Admission:
    """A thread-safe counter with a bound: admitted on Zenoh threads, released on the loop."""

    def __init__(self, capacity: int) -> None:
        self.capacity = capacity
        self._lock = threading.Lock()
        self._count = 0

    def admit(self) -> bool:
        with self._lock:
            if self._count >= self.capacity:
                return False
            self._count += 1
            return True

    def release(self) -> None:
        with self._lock:
            self._count = max(0, self._count - 1)

    @property
    def count(self) -> int:
        with self._lock:
            return self._count


@dataclass(frozen=True)
class _Pending:
    query: zenoh.Query
    name: str  # the last key chunk: the command name as received


class _CommandLane:
    """The commands of one axis, waiting to run one at a time in arrival order."""

    def __init__(self, actuator: str, capacity: int) -> None:
        self.actuator = actuator
        self.admission = _Admission(capacity)
        self.queue: asyncio.Queue[_Pending | None] = asyncio.Queue()
        self.worker: asyncio.Task[None] | None = None


class _Refusals:
    """Replies 'lane full' refusals from a thread of its own.

    A reply costs tens of microseconds on the Zenoh thread that received the query; a
    flood of refused commands answered there would delay every query behind it, the
    e-stop included. When even this queue is full the query is finalised without a
    reply (the querier sees no reply): a flood that large gets no answers.
    """

    def __init__(self, reply: Callable[[_Pending, str, str], None]) -> None:
        self._reply = reply
        self._queue: queue.Queue[tuple[_Pending, str, str] | None] = queue.Queue(
            REFUSALS_QUEUED_MAX
        )
        self._thread: threading.Thread | None = None
        self.dropped = 0

    def start(self) -> None:
        self._thread = threading.Thread(target=self._run, name="zenoh-refusals", daemon=True)
        self._thread.start()

    def refuse(self, pending: _Pending, actuator: str, reason: str) -> None:
        try:
            self._queue.put_nowait((pending, actuator, reason))
        except queue.Full:
            self.dropped += 1
            with contextlib.suppress(zenoh.ZError):
                pending.query.drop()  # type: ignore[no-untyped-call]

    def close(self) -> None:
        """Answer what is queued, stop the thread (blocking, at most a few seconds)."""
        thread, self._thread = self._thread, None
        if thread is None:
            return
        with contextlib.suppress(queue.Full):
            self._queue.put(None, timeout=REFUSALS_JOIN_TIMEOUT_S)
        thread.join(REFUSALS_JOIN_TIMEOUT_S)

    def _run(self) -> None:
        while (item := self._queue.get()) is not None:
            self._reply(*item)


class OperatorSurface:
    """Everything the daemon shows on Zenoh; ``start()`` then ``close()`` (idempotent)."""

    def __init__(
        self,
        axes: Mapping[str, OperatedAxis],
        settings: ZenohSettings,
        session: zenoh.Session | None = None,
        command_queue_capacity: int = COMMAND_QUEUE_CAPACITY,
    ) -> None:
        for name in axes:
            check_actuator_name(name)
        if command_queue_capacity < 1:
            raise ValueError(f"command_queue_capacity must be >= 1, got {command_queue_capacity}")
        self._axes = axes
        self._settings = settings
        self._keys = KeySpace(settings.prefix)
        self._session = session
        self._owns_session = session is None
        self._publisher: ZenohPublisher | None = None
        self._declared: list[zenoh.Queryable[None] | zenoh.LivelinessToken] = []
        self._tasks: set[asyncio.Task[None]] = set()
        self._lanes: dict[str, _CommandLane] = {}
        self._queue_capacity = command_queue_capacity
        self._reads = _Admission(READS_IN_FLIGHT_MAX)
        self._refusals = _Refusals(self._refuse_command)
        self._loop: asyncio.AbstractEventLoop | None = None
        self._closing = False
        self.daemon_id = ""
        self.estop_dispatches: deque[EstopDispatch] = deque(maxlen=ESTOP_DISPATCHES_KEPT)

    @property
    def publisher(self) -> ZenohPublisher:
        if self._publisher is None:
            raise RuntimeError("the operator surface is not started")
        return self._publisher

    @property
    def keys(self) -> KeySpace:
        return self._keys

    def commands_waiting(self, actuator: str) -> int:
        """Commands of ``actuator`` admitted and not finished (the running one included)."""
        lane = self._lanes.get(actuator)
        return 0 if lane is None else lane.admission.count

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
        self._refusals.start()
        for name in self._axes:
            lane = _CommandLane(name, self._queue_capacity)
            lane.worker = self._loop.create_task(
                self._run_lane(name, lane), name=f"zenoh-commands-{name}"
            )
            self._lanes[name] = lane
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
            "zenoh surface up",
            extra={
                "daemon": self.daemon_id,
                "listen": ",".join(self._settings.listen),
                "prefix": self._settings.prefix,
                "commands": self._settings.commands.value,
            },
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
        workers = []
        for actuator, lane in self._lanes.items():
            while not lane.queue.empty():  # waiting commands: answered, never run
                pending = lane.queue.get_nowait()
                if pending is not None:
                    self._refuse_command(pending, actuator, "the daemon is shutting down")
                    lane.admission.release()
            lane.queue.put_nowait(None)  # the worker ends after the command it is running
            if lane.worker is not None:
                workers.append(lane.worker)
        running = [*workers, *self._tasks]
        if running:
            # Cancelling an axis command half-way is a last resort: give it a moment first.
            _, pending_tasks = await asyncio.wait(running, timeout=IN_FLIGHT_GRACE_S)
            for task in pending_tasks:
                task.cancel()
            await asyncio.gather(*running, return_exceptions=True)
        await asyncio.to_thread(self._refusals.close)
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
        arrived = time.perf_counter()
        loop = self._loop
        estop = kind == "command" and str(query.key_expr) == self._keys.command(
            actuator, CommandName.ESTOP.value
        )
        # An e-stop reaches the axis even while the surface closes (the axes outlive it).
        if loop is None or (self._closing and not estop):
            self._reply_now(query, actuator, kind, "the daemon is shutting down")
            return
        try:
            if estop:
                # E-stop first: the frame goes on the bus from this thread, before the loop
                # (busy or stalled: a lab PC under load) has seen the query; then no lane,
                # no admission bound, straight to the loop for the latch and the reply.
                if self._settings.commands is not CommandAccess.READ_ONLY:
                    self._axes[actuator].estop_frame_now()
                loop.call_soon_threadsafe(self._spawn_estop, query, actuator, arrived)
                return
            if kind != "command":
                if not self._reads.admit():
                    self._reply_now(query, actuator, kind, "the daemon is busy; try again")
                    return
                loop.call_soon_threadsafe(self._spawn_read, query, actuator, kind)
                return
            name = str(query.key_expr).rsplit("/", 1)[-1]
            lane = self._lanes[actuator]
            if not lane.admission.admit():
                self._refusals.refuse(
                    _Pending(query, name),
                    actuator,
                    f"{name} refused: {lane.admission.capacity} commands of {actuator} are "
                    "already waiting; try again when they are done (estop is never queued)",
                )
                return
            try:
                loop.call_soon_threadsafe(self._enqueue_command, lane, _Pending(query, name))
            except RuntimeError:
                lane.admission.release()
                raise
        except RuntimeError:  # the loop is closed: the daemon is gone
            self._reply_now(query, actuator, kind, "the daemon is shutting down")

    def _refuse_command(self, pending: _Pending, actuator: str, reason: str) -> None:
        """Reply a refusal without consulting the axis (any thread)."""
        reply = CommandReply(ok=False, command=pending.name, actuator=actuator, reason=reason)
        with contextlib.suppress(zenoh.ZError):
            pending.query.reply(
                self._reply_key(pending.query, actuator, "command"),
                reply.model_dump_json(),
                encoding=JSON,
            )
            pending.query.drop()  # type: ignore[no-untyped-call]

    def _reply_now(self, query: zenoh.Query, actuator: str, kind: str, reason: str) -> None:
        if kind == "command":
            name = str(query.key_expr).rsplit("/", 1)[-1]
            self._refuse_command(_Pending(query, name), actuator, reason)
            return
        with contextlib.suppress(zenoh.ZError):
            error = ErrorReply(query=str(query.selector), reason=reason)
            query.reply_err(error.model_dump_json(), encoding=JSON)
            query.drop()  # type: ignore[no-untyped-call]

    # -- queries: event loop side -----------------------------------------------------

    def _own(self, coroutine: Coroutine[Any, Any, None], name: str) -> None:
        task = asyncio.get_running_loop().create_task(coroutine, name=name)
        self._tasks.add(task)
        task.add_done_callback(self._tasks.discard)

    def _spawn_read(self, query: zenoh.Query, actuator: str, kind: str) -> None:
        if self._closing:
            self._reads.release()
            self._reply_now(query, actuator, kind, "the daemon is shutting down")
            return
        self._own(self._answer_read(query, actuator, kind), f"zenoh-{kind}-{actuator}")

    def _spawn_estop(self, query: zenoh.Query, actuator: str, arrived: float) -> None:
        self._own(self._answer_estop(query, actuator, arrived), f"zenoh-estop-{actuator}")

    def _enqueue_command(self, lane: _CommandLane, pending: _Pending) -> None:
        if self._closing:
            lane.admission.release()
            self._refuse_command(pending, lane.actuator, "the daemon is shutting down")
            return
        lane.queue.put_nowait(pending)

    async def _run_lane(self, actuator: str, lane: _CommandLane) -> None:
        while (pending := await lane.queue.get()) is not None:
            try:
                await self._answer_command(pending.query, actuator)
            finally:
                lane.admission.release()
            # Neither Queue.get on a non-empty queue nor a command that never suspends
            # yields to the loop: without this, an e-stop waits for the whole lane. The
            # first yield runs the callbacks that arrived meanwhile (an e-stop creates
            # its task there), the second lets that task take its first step before the
            # next command holds the loop again.
            await asyncio.sleep(0)
            await asyncio.sleep(0)

    def _reply_key(self, query: zenoh.Query, actuator: str, kind: str) -> str:
        """A concrete key inside the query's: replies name the actuator they come from."""
        if kind != "command":
            return f"{self._keys.prefix}/{actuator}/{kind}"
        name = str(query.key_expr).rsplit("/", 1)[-1]
        return self._keys.command(actuator, name if _is_concrete(name) else "invalid")

    async def _answer_estop(self, query: zenoh.Query, actuator: str, arrived: float) -> None:
        axis = self._axes[actuator]
        try:
            if self._settings.commands is CommandAccess.READ_ONLY:
                reply = CommandReply(
                    ok=False,
                    command="estop",
                    actuator=actuator,
                    state=axis.state,
                    reason="estop refused: this daemon is a read-only deployment",
                )
            else:
                called = time.perf_counter()
                self.estop_dispatches.append(EstopDispatch(actuator, arrived, called))
                try:
                    await axis.estop()
                except Exception as exc:  # still answered: the operator must know
                    log.exception("estop failed", extra={"axis": actuator})
                    reply = CommandReply(
                        ok=False,
                        command="estop",
                        actuator=actuator,
                        state=axis.state,
                        reason=f"internal error: {type(exc).__name__}: {exc}",
                    )
                else:
                    log.warning(
                        "estop dispatched",
                        extra={"axis": actuator, "dispatch_ms": (called - arrived) * 1e3},
                    )
                    reply = CommandReply(
                        ok=True, command="estop", actuator=actuator, state=axis.state
                    )
            query.reply(
                self._reply_key(query, actuator, "command"),
                reply.model_dump_json(),
                encoding=JSON,
                express=True,  # unbatched; the priority is the query's (set by the client)
            )
        except asyncio.CancelledError:
            self._reply_now(query, actuator, "command", "the daemon is shutting down")
            raise
        except zenoh.ZError as exc:  # the querier went away or the session closed
            log.warning("zenoh reply failed", extra={"key": str(query.key_expr), "error": str(exc)})
        finally:
            with contextlib.suppress(zenoh.ZError):
                query.drop()  # type: ignore[no-untyped-call]

    async def _answer_command(self, query: zenoh.Query, actuator: str) -> None:
        key = str(query.key_expr)
        reply_key = self._reply_key(query, actuator, "command")
        try:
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
            query.reply(reply_key, reply.model_dump_json(), encoding=JSON)
        except asyncio.CancelledError:
            self._reply_now(query, actuator, "command", "the daemon is shutting down")
            raise
        except zenoh.ZError as exc:  # the querier went away or the session closed
            log.warning("zenoh reply failed", extra={"key": key, "error": str(exc)})
        finally:
            with contextlib.suppress(zenoh.ZError):
                query.drop()  # type: ignore[no-untyped-call]

    async def _answer_read(self, query: zenoh.Query, actuator: str, kind: str) -> None:
        key = str(query.key_expr)
        try:
            answer = await self._read(actuator, kind, query.parameters)
            if isinstance(answer, ErrorReply):
                query.reply_err(answer.model_dump_json(), encoding=JSON)
            else:
                query.reply(
                    self._reply_key(query, actuator, kind), answer.model_dump_json(), encoding=JSON
                )
        except asyncio.CancelledError:
            self._reply_now(query, actuator, kind, "the daemon is shutting down")
            raise
        except zenoh.ZError as exc:
            log.warning("zenoh reply failed", extra={"key": key, "error": str(exc)})
        finally:
            self._reads.release()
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
                problems = "; ".join(describe_validation_error(exc, "arguments", model))
                return refused(f"{name} refused: {problems}")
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
            log.exception("command failed", extra={"axis": actuator, "command": name})
            return refused(f"internal error: {type(exc).__name__}: {exc}")
        log.info(
            "command accepted",
            extra={"axis": actuator, "command": name, "state": axis.state.value},
        )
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


__all__ = ["EstopDispatch", "ObservedDaemon", "OperatedAxis", "OperatorSurface", "attach"]
