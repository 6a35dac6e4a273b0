"""Recording all bus traffic to a python-can log file (any format python-can reads back).

Frames come from two places: the notifier thread (received, with the bus's receive
timestamp) and the senders (the event loop, the ISO-TP threads: host frames, stamped when
``bus.send`` returned, ``is_rx=False``). A writer thread of its own holds them for
``REORDER_WINDOW_S`` and writes them in timestamp order, so a recording never goes back
in time even when the notifier thread runs behind the senders; file I/O never runs on the
notifier thread. A frame older than the last one written (a receive path later than the
window) is written at that last time and counted in :attr:`BusRecorder.late_frames`.

Formats by suffix, as python-can's ``can.Logger``: .asc .blf .csv .log .mf4 (needs asammdf)
.trc, and .asc/.csv/.log/.trc compressed as .gz. (Not .db: python-can 4.6's SqliteWriter
drops the frames still buffered when it stops.) Size-based rotation (``max_bytes``, python-can's
``can.SizedRotatingLogger``) for .asc .blf .csv .log. Replay with ``python -m can.player``.
"""

from __future__ import annotations

import copy
import heapq
import itertools
import logging
import struct
import threading
import time
from pathlib import Path

import can

from piezo_ilc.drivers.errors import BusError, ProtocolError

log = logging.getLogger(__name__)

# Frames are held this long before they are written in timestamp order: far longer than
# the notifier thread lags behind the senders on a loaded host (tens of milliseconds).
REORDER_WINDOW_S = 0.5
# How often the writer thread writes what has left the window.
WRITE_PERIOD_S = 0.1
# Formats python-can both writes and reads back completely (can.io MESSAGE_WRITERS and
# MESSAGE_READERS, without .txt, its printer, and .db, whose writer drops its last batch).
RECORDING_SUFFIXES = (".asc", ".blf", ".csv", ".log", ".mf4", ".trc")
# Those python-can's gzip support handles (not .blf, .db, .mf4).
COMPRESSIBLE_SUFFIXES = (".asc", ".csv", ".log", ".trc")
# Those can.SizedRotatingLogger rotates.
ROTATING_SUFFIXES = (".asc", ".blf", ".csv", ".log")


def recording_format(path: Path) -> str:
    """The format suffix of a recording path (".asc", ".log.gz", ...); ProtocolError if
    python-can cannot write it and read it back."""
    suffixes = [s.lower() for s in Path(path).suffixes]
    if len(suffixes) >= 2 and suffixes[-1] == ".gz" and suffixes[-2] in COMPRESSIBLE_SUFFIXES:
        return suffixes[-2] + ".gz"
    if suffixes and suffixes[-1] in RECORDING_SUFFIXES:
        return suffixes[-1]
    known = ", ".join(RECORDING_SUFFIXES + tuple(f"{s}.gz" for s in COMPRESSIBLE_SUFFIXES))
    raise ProtocolError(f"recording path {path} must end in one of {known}")


def check_rotation(path: Path, max_bytes: int | None) -> None:
    """ProtocolError unless ``max_bytes`` is None or a positive size for a rotatable format."""
    if max_bytes is None:
        return
    if isinstance(max_bytes, bool) or not isinstance(max_bytes, int) or max_bytes <= 0:
        raise ProtocolError(f"recording max_bytes must be a positive integer, got {max_bytes!r}")
    if recording_format(path) not in ROTATING_SUFFIXES:
        raise ProtocolError(
            f"size-based rotation needs one of {', '.join(ROTATING_SUFFIXES)}, not {path}")


class BusRecorder:
    """Writes every frame it is given to ``path``, in timestamp order (thread-safe)."""

    def __init__(self, path: Path, *, max_bytes: int | None = None) -> None:
        recording_format(path)
        check_rotation(path, max_bytes)
        try:
            self._writer: can.Listener = (
                can.Logger(str(path)) if max_bytes is None
                else can.SizedRotatingLogger(str(path), max_bytes=max_bytes))
        except (OSError, ValueError, ImportError) as exc:
            raise BusError(f"cannot record to {path}: {exc}") from exc
        self.path = Path(path)
        # BLF and ASC number their channels: python-can reads a number out of a channel's
        # name ("daemon-test-1cf94466" -> 94466, beyond BLF's 16 bits: the writer raised),
        # so frames go in on the file's one channel (one bus per recording)
        self._numbered_channels = recording_format(path).split(".")[1] in ("blf", "asc")
        self.frames_written = 0
        self.late_frames = 0
        self.write_errors = 0
        self._held: list[tuple[float, int, can.Message]] = []
        self._order = itertools.count()  # ties in time keep their arrival order
        self._lock = threading.Lock()
        self._last_written = 0.0
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._run, name="bus-recorder", daemon=True)
        self._thread.start()

    def record(self, msg: can.Message) -> None:
        """Hold ``msg`` for writing (any thread), written at ``msg.timestamp`` (epoch s;
        0: when it arrives here)."""
        stamp = msg.timestamp if msg.timestamp > 0 else time.time()
        with self._lock:
            heapq.heappush(self._held, (stamp, next(self._order), msg))

    def close(self) -> None:
        """Write everything held and close the file (idempotent)."""
        if self._stop.is_set():
            return
        self._stop.set()
        self._thread.join(timeout=5.0)
        self._write(until=float("inf"))
        try:
            self._writer.stop()
        except (OSError, ValueError) as exc:
            log.warning("closing the recording failed", extra={"path": str(self.path),
                                                                "error": str(exc)})

    def _run(self) -> None:
        while not self._stop.wait(WRITE_PERIOD_S):
            self._write(until=time.time() - REORDER_WINDOW_S)

    def _write(self, *, until: float) -> None:
        with self._lock:
            ready = []
            while self._held and self._held[0][0] <= until:
                ready.append(heapq.heappop(self._held))
        for stamp, _, msg in ready:
            if stamp < self._last_written:
                self.late_frames += 1
                msg = copy.copy(msg)  # received frames are shared with the clients
                msg.timestamp = self._last_written
            else:
                self._last_written = stamp
            if self._numbered_channels and isinstance(msg.channel, str):
                msg = copy.copy(msg)
                msg.channel = None
            try:
                self._writer.on_message_received(msg)
            except (OSError, ValueError, struct.error) as exc:  # disk full, file gone: count
                self.write_errors += 1
                if self.write_errors == 1:
                    log.error("writing the recording failed", extra={
                        "path": str(self.path), "error": str(exc)})
                continue
            self.frames_written += 1
