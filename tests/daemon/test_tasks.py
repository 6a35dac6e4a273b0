"""Every task's exception is retrieved and logged with its context (issue 18: "Task
exception was never retrieved ... TableMismatch" from a knot switch that failed as its
trial ended); ending a task never swallows the caller's own cancellation."""

from __future__ import annotations

import asyncio
import gc
import logging
from typing import Any

import pytest

from piezo_ilc.drivers.errors import TableMismatch
from piezo_ilc.service.axis.tasks import cancel_and_wait, failure_of, spawn


class _Unretrieved:
    """The loop's exception handler: what asyncio would report as never retrieved."""

    def __init__(self) -> None:
        self.reports: list[dict[str, Any]] = []

    def __call__(self, loop: asyncio.AbstractEventLoop, context: dict[str, Any]) -> None:
        self.reports.append(context)


async def _fails(after_s: float = 0.0) -> None:
    await asyncio.sleep(after_s)
    raise TableMismatch(0xA54E01FC, 0x3F0D4C8E, (0, 1))


async def _fails_when_cancelled() -> None:
    try:
        await asyncio.sleep(10.0)
    except asyncio.CancelledError:
        raise TableMismatch(0xA54E01FC, 0x3F0D4C8E, (0, 1)) from None


def _watch() -> _Unretrieved:
    handler = _Unretrieved()
    asyncio.get_running_loop().set_exception_handler(handler)
    return handler


async def _settle() -> None:
    """Let done callbacks run and dropped tasks be collected (the never-retrieved report
    comes from a task's finalizer)."""
    for _ in range(3):
        await asyncio.sleep(0)
    gc.collect()


async def test_a_task_that_failed_before_it_was_ended_is_logged_with_its_context(
    caplog: pytest.LogCaptureFixture,
) -> None:
    unretrieved = _watch()
    caplog.set_level(logging.WARNING, logger="piezo_ilc.service.axis.tasks")
    task = asyncio.ensure_future(_fails())
    await asyncio.sleep(0.01)
    assert task.done()
    await cancel_and_wait(task, "x: knot switch of trial 3")  # does not raise
    del task
    await _settle()
    assert unretrieved.reports == []
    records = [r for r in caplog.records if r.getMessage() == "task failed"]
    assert len(records) == 1
    assert records[0].context == "x: knot switch of trial 3"  # type: ignore[attr-defined]
    assert records[0].error.startswith("TableMismatch: board runs")  # type: ignore[attr-defined]


async def test_a_task_failing_while_cancelled_is_logged_not_raised(
    caplog: pytest.LogCaptureFixture,
) -> None:
    unretrieved = _watch()
    caplog.set_level(logging.WARNING, logger="piezo_ilc.service.axis.tasks")
    task = asyncio.ensure_future(_fails_when_cancelled())
    await asyncio.sleep(0)
    await cancel_and_wait(task, "x: early switch")
    assert isinstance(failure_of(task), TableMismatch)
    del task
    await _settle()
    assert unretrieved.reports == []
    assert [r.context for r in caplog.records  # type: ignore[attr-defined]
            if r.getMessage() == "task failed"] == ["x: early switch"]


async def test_a_spawned_task_nobody_awaits_is_logged_once(
    caplog: pytest.LogCaptureFixture,
) -> None:
    unretrieved = _watch()
    caplog.set_level(logging.WARNING, logger="piezo_ilc.service.axis.tasks")
    task = spawn(_fails(), "axis-x-follow", "x: knot switch to 17 Hz")
    await asyncio.sleep(0.01)
    await cancel_and_wait(task)  # sees the same failure: not logged twice
    del task
    await _settle()
    assert unretrieved.reports == []
    assert [r.context for r in caplog.records  # type: ignore[attr-defined]
            if r.getMessage() == "task failed"] == ["x: knot switch to 17 Hz"]


async def test_the_callers_cancellation_still_propagates() -> None:
    ending = asyncio.Event()

    async def slow_to_end() -> None:
        try:
            await asyncio.sleep(10.0)
        except asyncio.CancelledError:
            ending.set()
            await asyncio.sleep(10.0)  # cut short by the caller's cancellation below
            raise

    inner = asyncio.ensure_future(slow_to_end())
    await asyncio.sleep(0)
    outer = asyncio.ensure_future(cancel_and_wait(inner))
    await ending.wait()
    outer.cancel()  # the caller is cancelled while it waits for the task to end
    with pytest.raises(asyncio.CancelledError):
        await outer
    assert inner.cancelled()
