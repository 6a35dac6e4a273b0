"""Table upload path of the client: one ISO-TP transfer at a time, the board's verdict, and
the heartbeat that confirms it.

:class:`TableUploader` is owned by :class:`drivers.client.BoardClient` (created at
``connect()``, on the loop). The client hands it what arrives for the upload: the
UPLOAD_RESULT verdicts it decodes, the ISO-TP stack's errors, and the errors that end
every pending request (board silent, restarted, bus error, client closed). An ACCEPTED
verdict is believed only when a heartbeat after it shows the bank holding that table (its
data CRC, knot and length); anything else is :class:`UploadNotConfirmed`.
"""

from __future__ import annotations

import asyncio
from collections.abc import Callable
from dataclasses import dataclass

import isotp

from piezo_ilc.drivers.board_status import BankStatus, BoardStatus, Counters, UploadResult
from piezo_ilc.drivers.bus import IsoTpLink
from piezo_ilc.drivers.errors import (
    BoardError,
    BoardTimeout,
    BusError,
    UploadNotConfirmed,
    UploadRejected,
)
from piezo_ilc.drivers.heartbeat_watch import HeartbeatWatch
from piezo_ilc.drivers.protocol import codec
from piezo_ilc.drivers.protocol.constants import UPLOAD_BANK_UNKNOWN, UploadStatus
from piezo_ilc.drivers.protocol.tables import knot_hz
from piezo_ilc.drivers.timeouts import ISOTP_IDLE_TIMEOUT_S, SUPERVISOR_PERIOD_S

# How often a new upload looks whether a cut-short transfer has ended (a fifth of the
# supervisor period: short against the 1 s ISO-TP timeout it waits out).
LINK_IDLE_POLL_S = SUPERVISOR_PERIOD_S / 5
# A transfer whose flow control came late (a slow or loaded peer: can-isotp gives up after
# the flow-control timeout) is sent again, this many times in all (PROTOCOL.md, "Table
# transfer"): the board answers the cut-off one INCOMPLETE once its own consecutive-frame
# timeout has passed, so the host waits that long (plus a margin) before it sends again.
UPLOAD_ATTEMPTS = 3
RETRY_MARGIN_S = 0.5
# Heartbeats with a fresh report of the bank that may still show the old content after
# ACCEPTED (a board may assemble a heartbeat before storing): more means not confirmed.
CONFIRM_HEARTBEATS = 3


class _LateFlowControl(BoardTimeout):
    """The board's flow control did not come within the ISO-TP timeout (retried)."""


@dataclass(frozen=True)
class PlannedUpload:
    """What one transfer writes: the bank and the table as its BANK_STATUS must show it."""

    bank: int
    crc32: int
    knot_code: int
    table_length: int

    def shown_by(self, report: BankStatus) -> bool:
        return report.valid and (report.crc32, report.knot_code, report.table_length) == (
            self.crc32, self.knot_code, self.table_length)


def _describe(report: BankStatus) -> str:
    if not report.valid:
        return f"bank {report.bank} empty"
    return (f"bank {report.bank} CRC {report.crc32:#010x} knot code {report.knot_code} "
            f"length {report.table_length}")


class TableUploader:
    """Sends transfer payloads over ``link`` one at a time and awaits each confirmed verdict."""

    def __init__(self, link: IsoTpLink, watch: HeartbeatWatch, counters: Counters, *, fd: bool,
                 base_timeout_s: float, per_frame_timeout_s: float, isotp_timeout_s: float,
                 confirm_timeout_s: float, require_connected: Callable[[], None]) -> None:
        self.link = link
        self._watch = watch
        self._counters = counters
        self._payload_per_frame = 63 if fd else 7
        self._base_timeout_s = base_timeout_s
        self._per_frame_timeout_s = per_frame_timeout_s
        self._isotp_timeout_s = isotp_timeout_s
        self._confirm_timeout_s = confirm_timeout_s
        self._require_connected = require_connected
        self._lock = asyncio.Lock()
        self._pending: asyncio.Future[codec.UploadResultFrame] | None = None
        self._planned: PlannedUpload | None = None
        self._confirmation: asyncio.Future[BoardStatus] | None = None
        self._accepted_at = 0.0
        # every fail() (restart, loss, e-stop) counted: a retry never crosses one
        self._failures = 0
        self._last_failure: BoardError | None = None

    @property
    def frames_sent(self) -> int:
        return self.link.frames_sent

    async def transfer(self, payload: bytes, planned: PlannedUpload) -> UploadResult:
        """Send one transfer payload (``drivers.protocol.tables``); return once the board
        accepted it and a heartbeat shows ``planned`` in its bank. A transfer whose flow
        control came too late is sent again (UPLOAD_ATTEMPTS in all).

        Raises UploadRejected with the board's status and CRC, UploadNotConfirmed,
        BoardTimeout, BoardReset, BoardLost.
        """
        failures = self._failures
        for attempt in range(1, UPLOAD_ATTEMPTS + 1):
            try:
                return await self._transfer_once(payload, planned)
            except _LateFlowControl as late:
                self._counters.add("upload_retries")
                if attempt == UPLOAD_ATTEMPTS:
                    raise BoardTimeout(
                        f"table upload: no flow control in time, {UPLOAD_ATTEMPTS} attempts "
                        f"({late})") from late
                # the board's reception of the cut-off transfer ends with its own timeout;
                # its INCOMPLETE verdict, however late, precedes the next transfer's flow
                # control and is dropped as stale (on_verdict)
                await asyncio.sleep(self._isotp_timeout_s + RETRY_MARGIN_S)
                # a flow control that never came because the board restarted (or was lost,
                # or e-stopped) meanwhile is that failure, not a slow peer: no retry
                if self._failures != failures and self._last_failure is not None:
                    raise self._last_failure from late
        raise AssertionError("unreachable")  # pragma: no cover

    async def _transfer_once(self, payload: bytes, planned: PlannedUpload) -> UploadResult:
        async with self._lock:
            self._require_connected()
            link = self.link
            loop = asyncio.get_running_loop()
            await self._wait_link_idle()
            future: asyncio.Future[codec.UploadResultFrame] = loop.create_future()
            self._pending, self._planned, self._confirmation = future, planned, None
            frames_before = link.frames_sent
            started = loop.time()
            timeout = self._base_timeout_s + self._per_frame_timeout_s * (
                len(payload) / self._payload_per_frame
            )
            try:
                try:
                    link.send(payload)
                except (RuntimeError, ValueError) as exc:
                    raise BusError(f"ISO-TP send failed: {exc}") from exc
                try:
                    async with asyncio.timeout(timeout):
                        verdict = await future
                except TimeoutError as exc:
                    if future.done() and not future.cancelled() and (
                        future.exception() is not None
                    ):
                        raise
                    raise BoardTimeout(f"no upload verdict within {timeout:.1f} s") from exc
                if verdict.status is not UploadStatus.ACCEPTED:
                    raise UploadRejected(verdict.status, board_crc=verdict.crc32)
                confirmation = self._confirmation
                assert confirmation is not None  # armed with the ACCEPTED verdict
                await self._confirmed(confirmation, planned)
            finally:
                if self._confirmation is not None:
                    self._watch.disarm(self._confirmation)
                self._pending, self._planned, self._confirmation = None, None, None
            now = loop.time()
            return UploadResult(
                bank=planned.bank, crc32=planned.crc32, knot_hz=knot_hz(planned.knot_code),
                frames_sent=link.frames_sent - frames_before, duration_s=now - started,
                confirm_s=now - self._accepted_at, table_length=planned.table_length,
            )

    async def _confirmed(self, confirmation: asyncio.Future[BoardStatus],
                         planned: PlannedUpload) -> None:
        try:
            async with asyncio.timeout(self._confirm_timeout_s):
                await confirmation
        except TimeoutError as exc:
            if confirmation.done() and not confirmation.cancelled() and (
                confirmation.exception() is not None
            ):
                raise
            self._counters.add("uploads_unconfirmed")
            raise UploadNotConfirmed(
                planned.bank, planned.crc32, planned.knot_code,
                f"nothing matching within {self._confirm_timeout_s} s",
            ) from exc

    # ------------------------------------------------ loop side, called by the client
    def on_verdict(self, verdict: codec.UploadResultFrame, arrived_ns: int) -> None:
        """An UPLOAD_RESULT from the board (arrived at host monotonic ``arrived_ns``): the
        answer to the transfer in flight when it names its bank (or, cut off before the
        header, no bank) and came after that transfer's first flow control."""
        future, planned = self._pending, self._planned
        if future is None or future.done() or planned is None:
            return
        flow_control_ns = self.link.flow_control_since_send_ns
        if flow_control_ns is None or arrived_ns < flow_control_ns:
            # the board answers a transfer only after it has taken its first frame; an
            # answer before that is a cut-off transfer's late INCOMPLETE (PROTOCOL.md)
            self._counters.add("stale_upload_results")
            return
        if verdict.bank != planned.bank and not (
            verdict.status is UploadStatus.INCOMPLETE and verdict.bank == UPLOAD_BANK_UNKNOWN
        ):
            self._counters.add("foreign_upload_results")
            return
        if verdict.status is UploadStatus.ACCEPTED:
            if (verdict.crc32, verdict.table_length) != (planned.crc32, planned.table_length):
                future.set_exception(UploadRejected(
                    UploadStatus.CRC_MISMATCH,
                    f"board stored CRC {verdict.crc32:#010x} length {verdict.table_length}, "
                    f"sent {planned.crc32:#010x} length {planned.table_length}",
                    board_crc=verdict.crc32))
                return
            # armed now, synchronously: the heartbeat the board sends right after its
            # verdict may be decoded in this very batch of frames
            self._accepted_at = asyncio.get_running_loop().time()
            self._confirmation = self._watch.arm(self._confirming(planned))
        future.set_result(verdict)

    def _confirming(self, planned: PlannedUpload) -> Callable[[BoardStatus, frozenset[int]], bool]:
        seen = 0

        def verdict(status: BoardStatus, fresh_banks: frozenset[int]) -> bool:
            nonlocal seen
            if planned.bank not in fresh_banks:
                return False  # this heartbeat's report of the bank was lost
            report = status.banks[planned.bank]
            if planned.shown_by(report):
                return True
            seen += 1
            if seen >= CONFIRM_HEARTBEATS:
                self._counters.add("uploads_unconfirmed")
                raise UploadNotConfirmed(planned.bank, planned.crc32, planned.knot_code,
                                         _describe(report))
            return False

        return verdict

    def on_isotp_error(self, error: Exception) -> None:
        """The stack gave up waiting for flow control: the board stopped answering."""
        future = self._pending
        if isinstance(error, isotp.FlowControlTimeoutError) and future is not None and (
            not future.done()
        ):
            future.set_exception(_LateFlowControl(f"board stopped answering ({error})"))

    def fail(self, error: BoardError) -> None:
        """End the transfer in flight, if any, with ``error`` (also one waiting to be
        retried)."""
        self._failures += 1
        self._last_failure = error
        for future in (self._pending, self._confirmation):
            if future is not None and not future.done():
                future.set_exception(error)
                future.exception()  # retrieved here: an abandoned waiter is no warning

    # ---------------------------------------------------------------- internals
    async def _wait_link_idle(self) -> None:
        """Let a cut-short transfer (board reset, timeout) end before the next one starts,
        so its late errors and frames are not taken for the new transfer's."""
        try:
            async with asyncio.timeout(max(ISOTP_IDLE_TIMEOUT_S, 3 * self._isotp_timeout_s)):
                while self.link.transmitting():  # noqa: ASYNC110 (state lives in the stack thread)
                    await asyncio.sleep(LINK_IDLE_POLL_S)
        except TimeoutError as exc:
            raise BoardTimeout("the previous table transfer does not end") from exc
        await asyncio.sleep(0)  # run the error callbacks the old transfer left behind
