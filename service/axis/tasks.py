"""Tasks an axis owns: started held and watched, ended without losing their errors, and
without turning the caller's own cancellation into none.

Every task's exception is retrieved and logged with its context (the axis, what the task
was for), whether it ended on its own before anyone looked (a switch that failed at the
end of a trial) or while it was being cancelled; asyncio's "Task exception was never
retrieved" is a bug report, not a log line the daemon may produce.
"""

from __future__ import annotations

import asyncio
import contextlib
import logging
import weakref
from collections.abc import Coroutine
from typing import Any, TypeVar

log = logging.getLogger(__name__)

# Tasks whose failure was logged already (by a done callback, or by cancel_and_wait): one
# log record per failure. Weak: a finished task is not kept alive by having failed.
_LOGGED: weakref.WeakSet[asyncio.Future[Any]] = weakref.WeakSet()

T = TypeVar("T")


def failure_of(task: asyncio.Future[Any]) -> BaseException | None:
    """The exception ``task`` ended with (retrieved), None when it succeeded, was
    cancelled or is not done."""
    if not task.done() or task.cancelled():
        return None
    return task.exception()


def log_failure(task: asyncio.Future[Any], context: str | None = None) -> BaseException | None:
    """Retrieve ``task``'s exception and log it with the task's name and ``context``;
    returns it (None when there is none)."""
    error = failure_of(task)
    if error is not None and task not in _LOGGED:
        _LOGGED.add(task)
        name = task.get_name() if isinstance(task, asyncio.Task) else repr(task)
        log.warning(
            "task failed",
            extra={"task": name, "context": context or name,
                   "error": f"{type(error).__name__}: {error}"},
            exc_info=error,
        )
    return error


def spawn(work: Coroutine[Any, Any, T], name: str, context: str) -> asyncio.Task[T]:
    """``asyncio.create_task`` whose exception is retrieved and logged with ``context``
    when it ends, whoever holds it (the holder may still look at the outcome)."""
    task = asyncio.create_task(work, name=name)
    task.add_done_callback(lambda done: log_failure(done, context))
    return task


async def cancel_and_wait(task: asyncio.Future[Any] | None, context: str | None = None) -> None:
    """Cancel ``task`` and wait until it is done (its CancelledError is expected); an
    exception it ended with (before or while being cancelled) is retrieved and logged with
    ``context``, not raised: the caller is ending it because it no longer wants its
    outcome (look at ``failure_of`` first to act on it). When the caller itself is being
    cancelled meanwhile, that cancellation still propagates."""
    if task is None:
        return
    if not task.done():
        task.cancel()
        # awaiting the task itself (not asyncio.wait) waits until it is done even when the
        # caller is cancelled meanwhile: nothing it started is left running behind us
        with contextlib.suppress(asyncio.CancelledError, Exception):
            await task  # its exception is logged below
    log_failure(task, context)
    current = asyncio.current_task()
    if current is not None and current.cancelling():
        raise asyncio.CancelledError
