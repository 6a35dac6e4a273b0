"""How a faulted axis waits for its board: probe with capped exponential backoff.

Pure policy plus one loop; the probe, the clock and the sleep are injected, so the
fault → recover path runs in a unit test in milliseconds without a board.
"""

from __future__ import annotations

import asyncio
import logging
import math
import time
from collections.abc import Awaitable, Callable
from dataclasses import dataclass
from typing import Generic, TypeVar

from piezo_ilc.service.timeouts import RECOVERY_FIRST_RETRY_S, RECOVERY_MAX_RETRY_S

log = logging.getLogger(__name__)

T = TypeVar("T")


@dataclass(frozen=True)
class Backoff:
    """Delays before successive probes: first_s, first_s·factor, ... capped at max_s."""

    first_s: float = RECOVERY_FIRST_RETRY_S
    factor: float = 2.0
    max_s: float = RECOVERY_MAX_RETRY_S

    def __post_init__(self) -> None:
        if not (0.0 < self.first_s <= self.max_s and math.isfinite(self.max_s)):
            raise ValueError(f"need 0 < first_s <= max_s < inf, got {self.first_s}, {self.max_s}")
        if not (math.isfinite(self.factor) and self.factor >= 1.0):
            raise ValueError(f"factor must be finite and >= 1, got {self.factor}")

    def delay(self, attempt: int) -> float:
        """Delay before probe number ``attempt`` (0-based)."""
        if attempt < 0:
            raise ValueError(f"attempt must be >= 0, got {attempt}")
        # min() before the power would overflow for a board away for days
        exponent = min(attempt, 64)
        return float(min(self.max_s, self.first_s * self.factor**exponent))


@dataclass(frozen=True)
class Recovered(Generic[T]):
    """What the probe returned once it succeeded, after how many attempts and how long."""

    value: T
    attempts: int
    waited_s: float


class RecoveryPolicy:
    """Probe until the probe succeeds; failures of the ``retry_on`` kinds are retried.

    Parameters
    ----------
    backoff : Backoff
        Delays between probes.
    retry_on : tuple of exception types
        Failures that mean "still away"; anything else (a bug) propagates at once, and a
        cancellation always does.
    sleep, clock : callables
        ``asyncio.sleep`` and ``time.monotonic`` unless a test injects its own.
    """

    def __init__(
        self,
        backoff: Backoff,
        retry_on: tuple[type[BaseException], ...],
        sleep: Callable[[float], Awaitable[None]] = asyncio.sleep,
        clock: Callable[[], float] = time.monotonic,
    ) -> None:
        self.backoff = backoff
        self.retry_on = retry_on
        self._sleep = sleep
        self._clock = clock

    async def recover(self, probe: Callable[[], Awaitable[T]], what: str = "board") -> Recovered[T]:
        """Wait, probe, repeat with growing delays until ``probe()`` returns."""
        started = self._clock()
        attempt = 0
        while True:
            await self._sleep(self.backoff.delay(attempt))
            attempt += 1
            try:
                value = await probe()
            except self.retry_on as exc:
                log.debug("still away", extra={"what": what, "attempt": attempt, "error": exc})
                continue
            return Recovered(value, attempt, self._clock() - started)
