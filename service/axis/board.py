"""An axis's view of its board: the session protocol, the client behind it, and
``AxisBoard``, which owns the session and brings the board to rest.

Each axis holds one ``BoardSession`` (a ``drivers.client.BoardClient`` behind a narrow
protocol, so the campaign reads as the procedure and the tests see what is used), on a
transport shared per bus (``service.buses.BusPool``). ``AxisBoard`` is shared by the axis
(stop, e-stop, status) and its campaign runner (connect, trials, recovery).
"""

from __future__ import annotations

import asyncio
import contextlib
import logging
import math
from collections.abc import Awaitable, Callable
from dataclasses import dataclass
from typing import Protocol, Self, TypeVar

import numpy as np
import numpy.typing as npt

from piezo_ilc.drivers.client import BoardClient
from piezo_ilc.drivers.errors import BoardError, BusError, TableMismatch
from piezo_ilc.drivers.estop import send_estop
from piezo_ilc.drivers.motion_feed import TimedSegment, TrackedTarget
from piezo_ilc.drivers.protocol import codec
from piezo_ilc.drivers.protocol.constants import (
    TABLE_BANKS,
    TELEMETRY_CLASSIC_DECIMATION,
    FaultFlag,
    HoldMode,
)
from piezo_ilc.drivers.protocol.selection import BankContent
from piezo_ilc.drivers.stream import TelemetryBatch
from piezo_ilc.service.buses import BusPool
from piezo_ilc.service.config import ActuatorConfig
from piezo_ilc.service.errors import (
    BoardUnresponsive,
    EStopLatched,
    TelemetryStalled,
    TrialDataError,
    TrialTimeout,
)
from piezo_ilc.service.timeouts import CONNECT_TIMEOUT_S, PROBE_TIMEOUT_S

log = logging.getLogger(__name__)

T = TypeVar("T")

TWO_PI = 2.0 * math.pi
ESTOP_FAULT = FaultFlag.ESTOP.name  # as board_faults() names it
HEARTBEAT_POLL_S = 0.01  # the board heartbeats at 20 Hz; look at its latest this often

# What "the board is away or misbehaving" means to an axis: the driver's errors and the
# daemon's own verdicts on board behaviour. Builtins (OSError, TimeoutError) are not in it:
# a host bug that raises one must surface as an internal error, not as a board fault.
BOARD_FAULTS: tuple[type[BaseException], ...] = (
    BoardError,
    BoardUnresponsive,
    EStopLatched,
    TrialTimeout,
    TrialDataError,
    TelemetryStalled,
)


async def bounded(operation: Awaitable[T], timeout_s: float, what: str) -> T:
    """``operation`` within ``timeout_s``, else BoardUnresponsive naming ``what``."""
    scope = asyncio.timeout(timeout_s)
    try:
        async with scope:
            return await operation
    except TimeoutError as exc:
        if not scope.expired():
            raise  # the operation's own timeout (a driver BoardTimeout), not ours
        raise BoardUnresponsive(f"{what}: no answer within {timeout_s:g} s") from exc


@dataclass(frozen=True)
class BankSwitch:
    """Where a selection of banks took over: the α [rad] of the first sample under it
    (the board's unwrapped α, the telemetry's), as the board reported it."""

    selection: tuple[int, int]
    alpha_rad: float


class TelemetryStream(Protocol):
    """Telemetry batches from the moment of subscription; ``close`` ends it."""

    def __aiter__(self) -> Self: ...

    async def __anext__(self) -> TelemetryBatch: ...

    def close(self) -> None: ...


class BoardSession(Protocol):
    """What an axis needs from its board."""

    @property
    def telemetry_block_size(self) -> int:
        """Board samples per telemetry block, one sample sent per block (1 FD, 10 classic)."""
        ...

    def bank_contents(self) -> tuple[BankContent | None, ...]:
        """What each bank holds (data CRC, knot), as the latest heartbeat reports it."""
        ...

    def running_selection(self) -> tuple[int, int] | None:
        """The banks (low, high) the board runs, or None."""
        ...

    def activated_crc(self) -> int | None:
        """The selection CRC this host activated last, as its driver confirmed it (by the
        token of its own SELECT; None before one): what the board runs is this host's only
        when its heartbeat shows this CRC."""
        ...

    async def upload_table(
        self, codes: npt.NDArray[np.int16], bank: int, knot_hz: float | None = None
    ) -> int:
        """Write the tables to ``bank`` (not one the board runs) and return their CRC,
        once a heartbeat shows the bank holding them."""
        ...

    async def select_banks(
        self, low: int, high: int, at_alpha_rad: float | None = None
    ) -> BankSwitch:
        """Run banks (low, high) from ``at_alpha_rad`` on (None: the next cycle boundary;
        a board that stands switches at once) and say where they took over."""
        ...

    async def zero_position(self) -> None:
        """Make the current encoder position the zero of the board's reference."""
        ...

    async def enable(self) -> None: ...

    async def disable(self) -> None: ...

    async def stop(self) -> None: ...

    async def estop(self) -> None: ...

    def estop_now(self) -> None:
        """Put the ESTOP frame on the bus at once (no await, no queue); the board's
        acknowledgement is ``estop()``'s business."""
        ...

    def reported_crc(self) -> int | None:
        """The CRC of the tables the board's latest heartbeat says it runs (None: none yet)."""
        ...

    async def clear_fault(self) -> None: ...

    def set_step_frequency(self, frequency_hz: float,
                           at_time_s: float | None = None) -> float | None:
        """Walk at ``frequency_hz`` (queued lead ahead, or from ``at_time_s`` on the board's
        clock when that is later); the board time it takes effect."""
        ...

    def queue_motion(self, segments: list[TimedSegment], start_time_s: float, *,
                     streamed: bool = False, track: TrackedTarget | None = None) -> float:
        """Queue a planned motion from ``start_time_s`` (board clock), tracked onto
        ``track`` by the board's own loop; its start."""
        ...

    def controlled_stops(self) -> int:
        """Stops the board made on its own (underrun, host timeout) seen so far."""
        ...

    def last_controlled_stop(self) -> str | None:
        """The latest of them, in words (None: none)."""
        ...

    def set_hold(self, target_counts: int, counts_per_cycle: int, *, gain_per_s: int,
                 max_correction_hz: float) -> None:
        """The board tracks the queued motion to ``target_counts`` on its encoder."""
        ...

    def board_time_now(self) -> float:
        """The board's clock now [s] (estimated)."""
        ...

    def heartbeat_position(self) -> tuple[float, int] | None:
        """(board time [s], encoder counts) of the latest heartbeat (None before one)."""
        ...

    def board_restarts(self) -> int:
        """Restarts of the board this session has seen (its clock went back, POWER_ON
        came again): each voids the user's zero."""
        ...

    def table_mismatch(self) -> TableMismatch | None:
        """The mismatch the latest heartbeat shows (None: it reports what was activated)."""
        ...

    @property
    def lead_s(self) -> float: ...

    def motion_counters(self) -> tuple[int, int]:
        """(underruns, host timeouts) the board counted, modulo 256."""
        ...

    def interruption_between(self, start_s: float, end_s: float) -> str | None:
        """Why the board did not walk [start_s, end_s] as queued (None: it did)."""
        ...

    def telemetry(self) -> TelemetryStream: ...

    def board_faults(self) -> list[str]:
        """Names of the fault bits the board's latest heartbeat reports as latched."""
        ...

    async def close(self) -> None: ...


class ClientSession:
    """A connected ``BoardClient`` as a ``BoardSession``."""

    def __init__(self, client: BoardClient) -> None:
        self.client = client

    @property
    def telemetry_block_size(self) -> int:
        return 1 if self.client.fd else TELEMETRY_CLASSIC_DECIMATION

    def bank_contents(self) -> tuple[BankContent | None, ...]:
        status = self.client.status
        if status is None:
            return (None,) * TABLE_BANKS
        return tuple(bank.content if bank.valid else None for bank in status.banks)

    def running_selection(self) -> tuple[int, int] | None:
        status = self.client.status
        return None if status is None else status.selection

    def activated_crc(self) -> int | None:
        return self.client.expected_selection_crc

    async def upload_table(
        self, codes: npt.NDArray[np.int16], bank: int, knot_hz: float | None = None
    ) -> int:
        result = await self.client.upload_table(codes, bank=bank, knot_hz=knot_hz)
        return int(result.crc32)

    async def select_banks(
        self, low: int, high: int, at_alpha_rad: float | None = None
    ) -> BankSwitch:
        # bounded by the driver: the time f_alpha needs to reach the angle, plus a margin
        result = await self.client.select_banks(low, high, switch_alpha_rad=at_alpha_rad)
        return BankSwitch(result.selection, result.switch_alpha_rad)

    async def zero_position(self) -> None:
        await self.client.zero_position()

    async def enable(self) -> None:
        await self.client.enable()

    async def disable(self) -> None:
        await self.client.disable()

    async def stop(self) -> None:
        await self.client.stop()

    async def estop(self) -> None:
        await self.client.estop()

    def estop_now(self) -> None:
        # The driver puts the frame on the bus before it returns; its acknowledgement (or
        # failure) arrives later and is only logged here: estop() awaits it.
        self.client.estop_now().add_done_callback(_log_failed_estop)

    def reported_crc(self) -> int | None:
        status = self.client.status
        return None if status is None else status.selection_crc

    async def clear_fault(self) -> None:
        await self.client.clear_fault()

    def set_step_frequency(self, frequency_hz: float,
                           at_time_s: float | None = None) -> float | None:
        return self.client.set_step_frequency(frequency_hz, at_time_s)

    def queue_motion(self, segments: list[TimedSegment], start_time_s: float, *,
                     streamed: bool = False, track: TrackedTarget | None = None) -> float:
        return self.client.queue_motion(segments, start_time_s, streamed=streamed,
                                        track=track)

    def controlled_stops(self) -> int:
        return len(self.client.controlled_stops)

    def last_controlled_stop(self) -> str | None:
        stops = self.client.controlled_stops
        return None if not stops else (f"{stops[-1].cause} at board time "
                                       f"{stops[-1].seen_s:.3f} s")

    def set_hold(self, target_counts: int, counts_per_cycle: int, *, gain_per_s: int,
                 max_correction_hz: float) -> None:
        self.client.set_hold(target_counts, counts_per_cycle, mode=HoldMode.TRACK,
                             gain_per_s=gain_per_s, max_correction_hz=max_correction_hz)

    def board_time_now(self) -> float:
        return self.client.board_time_now()

    def table_mismatch(self) -> TableMismatch | None:
        return self.client.table_mismatch

    def heartbeat_position(self) -> tuple[float, int] | None:
        status = self.client.status
        return None if status is None else (status.time, status.position_counts)

    def board_restarts(self) -> int:
        return self.client.stats.board_resets

    @property
    def lead_s(self) -> float:
        return self.client.lead_s

    def motion_counters(self) -> tuple[int, int]:
        """(underruns, host timeouts) since power-up, modulo 256 (0, 0 before a heartbeat)."""
        status = self.client.status
        queue = None if status is None else status.queue
        return (0, 0) if queue is None else (queue.underruns, queue.host_timeouts)

    def interruption_between(self, start_s: float, end_s: float) -> str | None:
        for stop in self.client.controlled_stops:
            if stop.seen_s >= start_s and stop.since_s <= end_s:
                return (f"refused: the board stopped on its own ({stop.cause}) during the "
                        f"window, between board times {stop.since_s:.3f} and "
                        f"{stop.seen_s:.3f} s: it did not walk what was queued")
        return None

    def telemetry(self) -> TelemetryStream:
        return self.client.telemetry()

    def board_faults(self) -> list[str]:
        status = self.client.status
        if status is None:
            return []
        # POWER_ON only tells that the board (re)started; it is not a fault of the board.
        latched = status.fault_flags & ~FaultFlag.POWER_ON
        return [flag.name for flag in FaultFlag if flag and flag in latched and flag.name]

    async def close(self) -> None:
        await self.client.close()


async def open_session(pool: BusPool, config: ActuatorConfig) -> BoardSession:
    """Connect to the board of ``config`` on its shared bus (BoardTimeout if silent)."""
    transport = await pool.acquire(config.bus)
    motion = config.motion
    client = BoardClient(
        transport, config.node_id, fd=config.fd, lead_s=motion.lead_s,
        motion_config=codec.make_motion_config(motion.deceleration_hz_per_s,
                                               motion.host_timeout_s))
    await client.connect()
    return ClientSession(client)


def send_sessionless_estop(pool: BusPool, config: ActuatorConfig) -> None:
    """The ESTOP frame for ``config``'s board straight on its bus, no session needed
    (BusError when the daemon holds no open transport of that bus)."""
    transport = pool.opened(config.bus)
    if transport is None:
        raise BusError(f"e-stop: the bus {config.bus.channel!r} is not open")
    send_estop(transport, config.node_id)


def _log_failed_estop(future: asyncio.Future[codec.CommandAck]) -> None:
    if not future.cancelled() and future.exception() is not None:
        log.warning("e-stop not acknowledged", extra={"error": str(future.exception())})


class AxisBoard:
    """One axis's board: the session (opened, lost, reopened), what the daemon last told
    it (step frequency, enabled, the tables it runs) and the commands that stop it."""

    def __init__(
        self,
        name: str,
        open_session: Callable[[], Awaitable[BoardSession]],
        send_estop: Callable[[], None] | None = None,
    ) -> None:
        self.name = name
        self._open = open_session
        # the e-stop of a board no session is open to (fresh daemon, after a board loss)
        self._send_sessionless_estop = send_estop
        self.session: BoardSession | None = None
        self.enabled = False
        self.running_crc: int | None = None  # CRC of the tables the board runs, as confirmed
        self.commanded_hz = 0.0  # the step frequency last sent
        # board time the commanded step frequency takes effect (queued lead ahead)
        self.frequency_effective_s = -math.inf
        # told of every new session, its first heartbeat in hand (the axis reads the
        # encoder there: the machine frame)
        self.on_adopt: Callable[[BoardSession], None] | None = None

    async def connect(self) -> BoardSession:
        """The open session, opened now if there is none (BOARD_FAULTS when away)."""
        if self.session is None:
            self.adopt(await bounded(self._open(), CONNECT_TIMEOUT_S, "connect"))
        assert self.session is not None
        return self.session

    def adopt(self, session: BoardSession) -> None:
        """Take a freshly opened session (it knows nothing of tables or enable yet)."""
        self.session, self.enabled, self.running_crc = session, False, None
        if self.on_adopt is not None:
            self.on_adopt(session)

    async def probe(self) -> BoardSession:
        """Open a new session and have the board acknowledge clear_fault, unless its
        e-stop is latched (that only the operator clears); a half-opened session is closed
        on every failure (cancellation included)."""
        session = await bounded(self._open(), CONNECT_TIMEOUT_S, "connect")
        try:
            if ESTOP_FAULT not in session.board_faults():
                await bounded(session.clear_fault(), PROBE_TIMEOUT_S, "clear fault")
        except BaseException:
            with contextlib.suppress(*BOARD_FAULTS):
                await session.close()
            raise
        return session

    def set_step_frequency(self, frequency_hz: float, at_time_s: float | None = None) -> None:
        """Walk at ``frequency_hz`` from now (lead ahead) or from board time ``at_time_s``
        (kept as the commanded value without a session)."""
        self.commanded_hz = frequency_hz
        if self.session is not None:
            effective = self.session.set_step_frequency(frequency_hz, at_time_s)
            if effective is not None:
                self.frequency_effective_s = effective

    def interruption_between(self, start_s: float, end_s: float) -> str | None:
        """Why the board did not walk [start_s, end_s] (board clock) as queued: a
        controlled stop of its own in that span (None: there was none)."""
        return None if self.session is None else self.session.interruption_between(
            start_s, end_s)

    def board_time_now(self) -> float | None:
        """The board's clock now [s] (None without a session or before its telemetry)."""
        if self.session is None:
            return None
        try:
            return self.session.board_time_now()
        except BoardError:
            return None

    def faults(self) -> list[str]:
        """Fault bits latched on the board, as its latest heartbeat reports them."""
        return [] if self.session is None else self.session.board_faults()

    def check_tables(self) -> None:
        """Forget what the daemon believes the board runs unless its heartbeat says so too
        (a session kept across campaigns, another host's upload): the next trial uploads."""
        if self.session is None or self.session.reported_crc() != self.running_crc:
            self.running_crc = None

    def estop_latched(self) -> bool:
        """The board's latest heartbeat reports its e-stop latched (from any node)."""
        return ESTOP_FAULT in self.faults()

    async def clear_faults(self) -> None:
        """The operator's clear_fault: every latched bit, the e-stop included; returns once
        a heartbeat no longer reports the e-stop (BoardUnresponsive if none does)."""
        session = await self.connect()
        await bounded(session.clear_fault(), PROBE_TIMEOUT_S, "clear fault")
        await bounded(self._estop_released(), PROBE_TIMEOUT_S, "e-stop release")

    async def _estop_released(self) -> None:
        while self.estop_latched():  # noqa: ASYNC110 - a session has no heartbeat event
            await asyncio.sleep(HEARTBEAT_POLL_S)

    async def halt(self, timeout_s: float) -> None:
        """Best effort: f_alpha to 0, stop, disable. Errors are logged, not raised."""
        await self._bring_to_rest(
            timeout_s, "halt incomplete", lambda board: board.stop(), lambda board: board.disable()
        )

    def estop_now(self) -> None:
        """The ESTOP frame on the bus now: no lock, no queue, nothing awaited first; with
        no session open, straight on the bus (a board nobody is connected to may walk)."""
        self.commanded_hz = 0.0
        session = self.session
        try:
            if session is not None:
                session.estop_now()
            elif self._send_sessionless_estop is not None:
                self._send_sessionless_estop()
                log.info("e-stop sent without a session", extra={"axis": self.name})
            else:
                log.warning("e-stop frame not sent: no session and no bus",
                            extra={"axis": self.name})
        except BOARD_FAULTS as exc:
            log.warning("e-stop frame not sent", extra={"axis": self.name, "error": str(exc)})

    def estop_frame_now(self) -> None:
        """The bare ESTOP frame on this board's bus, from any thread (the transport sends
        one frame at a time under its lock); nothing else changes here. Without a bus yet
        (nothing ever opened it), the loop's ``estop_now`` reports it."""
        if self._send_sessionless_estop is None:
            return
        try:
            self._send_sessionless_estop()
        except BOARD_FAULTS as exc:
            log.warning("e-stop frame not sent", extra={"axis": self.name, "error": str(exc)})

    async def estop(self, timeout_s: float) -> None:
        """Best effort: f_alpha to 0, then the board's emergency stop (acknowledged).
        Without a session there is nothing to acknowledge: ``estop_now`` put the frame on
        the bus already."""
        await self._bring_to_rest(timeout_s, "e-stop not acknowledged", lambda board: board.estop())

    async def _bring_to_rest(
        self,
        timeout_s: float,
        failure: str,
        *commands: Callable[[BoardSession], Awaitable[None]],
    ) -> None:
        self.commanded_hz = 0.0
        session = self.session
        if session is None:
            return
        try:
            session.set_step_frequency(0.0)
            for command in commands:
                await bounded(command(session), timeout_s, failure)
        except BOARD_FAULTS as exc:
            log.warning(failure, extra={"axis": self.name, "error": str(exc)})
        self.enabled = False

    async def close(self) -> None:
        """Close the session (idempotent; errors are logged)."""
        session, self.session = self.session, None
        self.enabled, self.running_crc, self.commanded_hz = False, None, 0.0
        if session is not None:
            try:
                await session.close()
            except BOARD_FAULTS as exc:
                log.warning("close failed", extra={"axis": self.name, "error": str(exc)})
