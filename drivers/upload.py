"""Table upload path of the client: one ISO-TP transfer at a time and the board's verdict.

:class:`TableUploader` is owned by :class:`drivers.client.BoardClient` (created at
``connect()``, on the loop). The client hands it what arrives for the upload: the
UPLOAD_RESULT verdicts it decodes, the ISO-TP stack's errors, and the errors that end
every pending request (board silent, restarted, bus error, client closed).
"""

from __future__ import annotations

import asyncio
from collections.abc import Callable

import isotp

from piezo_ilc.drivers.board_status import UploadResult
from piezo_ilc.drivers.bus import IsoTpLink
from piezo_ilc.drivers.errors import BoardError, BoardTimeout, BusError, UploadRejected
from piezo_ilc.drivers.protocol import codec
from piezo_ilc.drivers.protocol.constants import UploadStatus
from piezo_ilc.drivers.timeouts import ISOTP_IDLE_TIMEOUT_S, SUPERVISOR_PERIOD_S

# How often a new upload looks whether a cut-short transfer has ended (a fifth of the
# supervisor period: short against the 1 s ISO-TP timeout it waits out).
LINK_IDLE_POLL_S = SUPERVISOR_PERIOD_S / 5


class TableUploader:
    """Sends transfer payloads over ``link`` one at a time and awaits each verdict."""

    def __init__(self, link: IsoTpLink, *, fd: bool, base_timeout_s: float,
                 per_frame_timeout_s: float, isotp_timeout_s: float,
                 require_connected: Callable[[], None]) -> None:
        self.link = link
        self._payload_per_frame = 63 if fd else 7
        self._base_timeout_s = base_timeout_s
        self._per_frame_timeout_s = per_frame_timeout_s
        self._isotp_timeout_s = isotp_timeout_s
        self._require_connected = require_connected
        self._lock = asyncio.Lock()
        self._pending: asyncio.Future[codec.UploadResultFrame] | None = None

    @property
    def frames_sent(self) -> int:
        return self.link.frames_sent

    async def transfer(self, payload: bytes, *, expected_crc: int | None = None) -> UploadResult:
        """Send one raw transfer payload (``drivers.protocol.tables``) and await the verdict.

        Raises UploadRejected with the board's status; BoardTimeout, BoardReset, BoardLost.
        """
        async with self._lock:
            self._require_connected()
            link = self.link
            loop = asyncio.get_running_loop()
            await self._wait_link_idle()
            future: asyncio.Future[codec.UploadResultFrame] = loop.create_future()
            self._pending = future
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
                async with asyncio.timeout(timeout):
                    verdict = await future
            except TimeoutError as exc:
                if future.done() and not future.cancelled() and future.exception() is not None:
                    raise
                raise BoardTimeout(f"no upload verdict within {timeout:.1f} s") from exc
            finally:
                self._pending = None
            if verdict.status is not UploadStatus.ACCEPTED:
                raise UploadRejected(verdict.status)
            if expected_crc is not None and verdict.crc32 != expected_crc:
                raise UploadRejected(
                    UploadStatus.CRC_MISMATCH,
                    f"board stored CRC {verdict.crc32:#010x}, sent {expected_crc:#010x}",
                )
            return UploadResult(
                bank=verdict.bank, crc32=verdict.crc32,
                frames_sent=link.frames_sent - frames_before,
                duration_s=loop.time() - started, table_length=verdict.table_length,
            )

    # ------------------------------------------------ loop side, called by the client
    def on_verdict(self, verdict: codec.UploadResultFrame) -> None:
        """An UPLOAD_RESULT from the board: the answer to the transfer in flight, if any."""
        future = self._pending
        if future is not None and not future.done():
            future.set_result(verdict)

    def on_isotp_error(self, error: Exception) -> None:
        """The stack gave up waiting for flow control: the board stopped answering."""
        future = self._pending
        if isinstance(error, isotp.FlowControlTimeoutError) and future is not None and (
            not future.done()
        ):
            future.set_exception(BoardTimeout(f"table upload: board stopped answering ({error})"))

    def fail(self, error: BoardError) -> None:
        """End the transfer in flight, if any, with ``error``."""
        future = self._pending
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
