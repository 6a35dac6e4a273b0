"""Recovery policy: capped exponential backoff, and the fault → recover → paused path of an
axis, run in milliseconds without a board (fake session, injected sleep and clock)."""

from __future__ import annotations

import asyncio
import time
import zlib
from pathlib import Path
from typing import Self

import numpy as np
import numpy.typing as npt
import pytest

from piezo_ilc.drivers.errors import BoardLost
from piezo_ilc.drivers.protocol.selection import BankContent, selection_crc
from piezo_ilc.drivers.protocol.tables import knot_code
from piezo_ilc.drivers.stream import TelemetryBatch
from piezo_ilc.service.api.models import AxisState, SetParams
from piezo_ilc.service.axis import Axis
from piezo_ilc.service.axis.axis import MAX_WAITING_COMMANDS
from piezo_ilc.service.axis.board import BOARD_FAULTS, BankSwitch, BoardSession
from piezo_ilc.service.axis.recovery import Backoff, RecoveryPolicy
from piezo_ilc.service.config import ActuatorConfig
from piezo_ilc.service.errors import CommandRejected
from piezo_ilc.service.ledger import CampaignStatus, Ledger
from tests.rig import Recorder, wait_state

BUS = {"interface": "virtual", "channel": "no-board"}  # never opened: the sessions are fakes


class FakeClock:
    """Sleep and clock that advance simulated time only."""

    def __init__(self) -> None:
        self.now = 0.0
        self.sleeps: list[float] = []

    async def sleep(self, seconds: float) -> None:
        self.sleeps.append(seconds)
        self.now += seconds
        await asyncio.sleep(0)

    def clock(self) -> float:
        return self.now


def test_backoff_doubles_up_to_its_cap() -> None:
    backoff = Backoff(first_s=0.5, factor=2.0, max_s=10.0)
    assert [backoff.delay(n) for n in range(7)] == [0.5, 1.0, 2.0, 4.0, 8.0, 10.0, 10.0]
    assert backoff.delay(10_000) == 10.0  # a board away for days does not overflow
    with pytest.raises(ValueError, match="first_s"):
        Backoff(first_s=0.0)
    with pytest.raises(ValueError, match="factor"):
        Backoff(factor=0.5)


async def test_recover_retries_board_faults_with_backoff() -> None:
    fake = FakeClock()
    policy = RecoveryPolicy(Backoff(0.5, 2.0, 3.0), BOARD_FAULTS, fake.sleep, fake.clock)
    failures = 4

    async def probe() -> str:
        nonlocal failures
        if failures:
            failures -= 1
            raise BoardLost("silent")
        return "session"

    recovered = await policy.recover(probe)
    assert (recovered.value, recovered.attempts) == ("session", 5)
    assert fake.sleeps == [0.5, 1.0, 2.0, 3.0, 3.0]
    assert recovered.waited_s == pytest.approx(9.5, abs=1e-12)


async def test_a_bug_in_the_probe_is_not_retried() -> None:
    fake = FakeClock()
    policy = RecoveryPolicy(Backoff(), BOARD_FAULTS, fake.sleep, fake.clock)

    async def probe() -> None:
        raise OSError("a host bug, not the board")

    with pytest.raises(OSError, match="host bug"):
        await policy.recover(probe)
    assert len(fake.sleeps) == 1


class _Stream:
    def __init__(self, error: BaseException) -> None:
        self._error = error

    def __aiter__(self) -> Self:
        return self

    async def __anext__(self) -> TelemetryBatch:
        await asyncio.sleep(0)
        raise self._error

    def close(self) -> None:
        pass


class FakeSession:
    """A board session whose telemetry stops with ``BoardLost`` at once."""

    telemetry_block_size = 1

    def __init__(self, log: list[str]) -> None:
        self.log = log
        self.banks: tuple[BankContent | None, ...] = (None, None, None)
        self.selection: tuple[int, int] | None = None

    def bank_contents(self) -> tuple[BankContent | None, ...]:
        return self.banks

    def running_selection(self) -> tuple[int, int] | None:
        return self.selection

    def activated_crc(self) -> int | None:
        if self.selection is None:
            return None
        low, high = self.selection
        return selection_crc(self.banks[low], self.banks[high])

    async def upload_table(
        self, codes: npt.NDArray[np.int16], bank: int, knot_hz: float | None = None
    ) -> int:
        self.log.append(f"upload {bank}")
        crc = zlib.crc32(np.ascontiguousarray(codes, dtype="<i2").tobytes())
        banks = list(self.banks)
        banks[bank] = BankContent(crc, knot_code(knot_hz))
        self.banks = tuple(banks)
        return crc

    async def select_banks(
        self, low: int, high: int, at_alpha_rad: float | None = None
    ) -> BankSwitch:
        self.log.append(f"select {low} {high}")
        self.selection = (low, high)
        return BankSwitch((low, high), 0.0)

    async def zero_position(self) -> None:
        self.log.append("zero")

    async def enable(self) -> None:
        self.log.append("enable")

    async def disable(self) -> None:
        self.log.append("disable")

    async def stop(self) -> None:
        self.log.append("stop")

    async def estop(self) -> None:
        self.log.append("estop")

    def estop_now(self) -> None:
        self.log.append("estop_now")

    def reported_crc(self) -> int | None:
        return None

    async def clear_fault(self) -> None:
        self.log.append("clear_fault")

    def set_step_frequency(self, frequency_hz: float,
                           at_time_s: float | None = None) -> float | None:
        return None

    def heartbeat_position(self) -> tuple[float, int] | None:
        return None  # no heartbeat: the encoder is not read

    def board_restarts(self) -> int:
        return 0

    def table_mismatch(self) -> None:
        return None

    def telemetry(self) -> _Stream:
        return _Stream(BoardLost("no heartbeat for 1 s"))

    def board_faults(self) -> list[str]:
        return []

    async def close(self) -> None:
        self.log.append("close")


async def test_fault_recover_pause_without_a_board(tmp_path: Path) -> None:
    fake = FakeClock()
    log: list[str] = []
    opened = 0
    away_for = 3  # probes that find no board

    async def open_session(_config: ActuatorConfig) -> BoardSession:
        nonlocal opened, away_for
        opened += 1
        if opened > 1 and away_for:
            away_for -= 1
            raise BoardLost("nobody answers")
        return FakeSession(log)

    ledger = Ledger(tmp_path / "l.db")
    recorder = Recorder()
    policy = RecoveryPolicy(Backoff(0.5, 2.0, 10.0), BOARD_FAULTS, fake.sleep, fake.clock)
    axis = Axis(ActuatorConfig(name="x", bus=BUS), ledger, open_session, recorder, recovery=policy)
    started = time.monotonic()
    try:
        await axis.load()
        await axis.start()
        await wait_state(axis, AxisState.PAUSED, timeout_s=5.0)
        elapsed_s = time.monotonic() - started
        assert axis.reason is not None
        assert axis.reason.startswith("board back after board fault: BoardLost")
        states = [s.state for s in recorder.statuses]
        assert AxisState.FAULT in states
        assert states.index(AxisState.FAULT) < len(states) - 1
        assert fake.sleeps == [0.5, 1.0, 2.0, 4.0]  # three probes failed, the fourth found it
        assert log.count("clear_fault") == 1
        campaign = ledger.open_campaign("x")
        assert campaign is not None and campaign.status is CampaignStatus.PAUSED
        print(f"\nfault -> recover -> paused in {elapsed_s * 1e3:.1f} ms of wall time "
              f"({sum(fake.sleeps):.1f} s of simulated backoff)")
        assert elapsed_s < 5.0
    finally:
        await axis.shutdown()
        ledger.close()




async def test_estop_bypasses_the_command_queue_and_a_flood_is_refused(tmp_path: Path) -> None:
    log: list[str] = []

    async def open_session(_config: ActuatorConfig) -> BoardSession:
        return FakeSession(log)

    ledger = Ledger(tmp_path / "l.db")
    axis = Axis(ActuatorConfig(name="x", bus=BUS), ledger, open_session, Recorder())
    try:
        await axis.load()
        await axis.board.connect()
        await axis._command_lock.acquire()  # a long command holds the axis
        flood = [asyncio.create_task(axis.set_params(SetParams(cycles_per_trial=3)))
                 for _ in range(3 * MAX_WAITING_COMMANDS)]
        await asyncio.sleep(0)
        refused = [t for t in flood if t.done() and isinstance(t.exception(), CommandRejected)]
        assert len(refused) == 2 * MAX_WAITING_COMMANDS
        assert "already waiting" in str(refused[0].exception())
        estop = asyncio.create_task(axis.estop())
        await asyncio.sleep(0)
        assert log == ["estop_now"]  # on the bus while the lock is still held
        axis._command_lock.release()
        await estop
        assert axis.state is AxisState.FAULT
        await asyncio.gather(*flood, return_exceptions=True)
    finally:
        await axis.shutdown()
        ledger.close()
