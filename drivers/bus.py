"""The CAN bus side of the driver: configuration, opening a python-can bus by name, and a
transport that routes received frames by node id so several clients share one bus.

python-can style: one abstract bus (``can.BusABC``), back-ends chosen by ``interface``
name, extra back-end arguments in ``BusConfig.options``. :meth:`CanTransport.open` is the
one place the host opens a bus. The transport owns the bus, one ``can.Notifier`` (a reader
thread), the optional traffic recorder (:mod:`drivers.recording`) and the ISO-TP stacks
(can-isotp's ``NotifierBasedCanStack`` on the same notifier).
"""

from __future__ import annotations

import contextlib
import logging
import socket
import threading
import time
from collections.abc import Callable, Mapping
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import can

from piezo_ilc.drivers.errors import BusError, BusOff, ProtocolError
from piezo_ilc.drivers.protocol.constants import (
    COMMAND_ID,
    HOLD_ID,
    HOST_ALIVE_ID,
    ISOTP_BOARD_TO_HOST_ID,
    ISOTP_FD_BOARD_TO_HOST_ID,
    ISOTP_FD_HOST_TO_BOARD_ID,
    ISOTP_HOST_TO_BOARD_ID,
    MOTION_CONFIG_ID,
    RETIRED_SETPOINT_ID,
    SEGMENT_ID,
    SELECT_ID,
    frame_id,
    isotp_ids,
    split_id,
)
from piezo_ilc.drivers.protocol.isotp_stack import ISOTP_TIMEOUT_S, FilteredNotifierStack
from piezo_ilc.drivers.recording import BusRecorder, check_rotation, recording_format

log = logging.getLogger(__name__)

# SocketCAN error class bit for "bus off" (linux/can/error.h CAN_ERR_BUSOFF); python-can
# hands error frames over with this class in the arbitration id.
CAN_ERR_BUSOFF = 0x00000040
# Linux's SO_RCVBUFFORCE (asm-generic/socket.h), which Python's socket module does not name:
# SO_RCVBUF beyond net.core.rmem_max for a process with CAP_NET_ADMIN.
SO_RCVBUFFORCE = getattr(socket, "SO_RCVBUFFORCE", 33)
# How long the notifier's reader thread blocks in recv(): bounds how fast close() returns.
NOTIFIER_POLL_S = 0.05
# After a failing recv() the reader thread pauses this long before trying again, so a
# dead interface does not spin a core.
RECV_ERROR_BACKOFF_S = 0.1
# Frames the host sends; received copies of them (another host, an echo) are not routed.
_HOST_BASES = frozenset({COMMAND_ID, SELECT_ID, SEGMENT_ID, HOLD_ID, MOTION_CONFIG_ID,
                         HOST_ALIVE_ID, RETIRED_SETPOINT_ID, ISOTP_HOST_TO_BOARD_ID,
                         ISOTP_FD_HOST_TO_BOARD_ID})
# The board's ISO-TP frames go to the ISO-TP stacks, which listen on the notifier directly.
_ISOTP_BOARD_BASES = frozenset({ISOTP_BOARD_TO_HOST_ID, ISOTP_FD_BOARD_TO_HOST_ID})
# can.Bus arguments BusConfig sets itself; options may not repeat them.
_BUS_KEYWORDS = frozenset({"interface", "channel", "bitrate", "fd", "data_bitrate",
                           "receive_own_messages"})
OptionValue = str | int | float | bool

FrameSink = Callable[[can.Message], None]
ErrorSink = Callable[[BusError], None]


@dataclass(frozen=True)
class BusConfig:
    """Which CAN bus to open and how: python-can interface and channel, rates, FD, extra
    back-end arguments, the socket receive buffer, recording.

    - ``options``: further keyword arguments for ``can.Bus`` (e.g. python-can-remote's);
      they may not repeat the fields above them.
    - ``receive_buffer_bytes``: SO_RCVBUF of a SocketCAN socket (socketcan only): room
      for the frames that arrive while the host is busy (FD telemetry is 1429 frames/s).
    - ``log_path``: record all traffic, format by suffix (``drivers.recording``);
      ``log_max_bytes``: rotate to a new file at this size (.asc .blf .csv .log).
    """

    interface: str
    channel: str
    bitrate: int = 1_000_000
    fd: bool = False
    data_bitrate: int = 5_000_000
    receive_own_messages: bool = False
    options: Mapping[str, OptionValue] = field(default_factory=dict)
    receive_buffer_bytes: int | None = None
    log_path: Path | None = None
    log_max_bytes: int | None = None

    def __post_init__(self) -> None:
        if not self.interface or not self.channel:
            raise ProtocolError("BusConfig needs an interface and a channel")
        if self.bitrate <= 0 or self.data_bitrate <= 0:
            raise ProtocolError("bit rates must be positive")
        repeated = sorted(_BUS_KEYWORDS & set(self.options))
        if repeated:
            raise ProtocolError(f"bus options repeat BusConfig fields: {', '.join(repeated)}")
        for key, value in self.options.items():
            if not isinstance(key, str) or not isinstance(value, str | int | float | bool):
                raise ProtocolError(f"bus option {key!r}: {value!r} is not a plain value")
        if self.receive_buffer_bytes is not None:
            size = self.receive_buffer_bytes
            if isinstance(size, bool) or not isinstance(size, int) or size <= 0:
                raise ProtocolError(
                    f"receive_buffer_bytes must be a positive integer, got {size!r}")
            if self.interface != "socketcan":
                raise ProtocolError("receive_buffer_bytes applies to the socketcan interface")
        if self.log_path is not None:
            recording_format(Path(self.log_path))
            check_rotation(Path(self.log_path), self.log_max_bytes)
        elif self.log_max_bytes is not None:
            raise ProtocolError("log_max_bytes without a log_path")


def open_bus(config: BusConfig) -> can.BusABC:
    """Open the python-can bus named by ``config``; failures become :class:`BusError`.

    (Hosts open buses through :meth:`CanTransport.open`; this is also the board side's.)
    """
    kwargs: dict[str, Any] = {
        "interface": config.interface,
        "channel": config.channel,
        "receive_own_messages": config.receive_own_messages,
    }
    if config.interface != "socketcan":
        # SocketCAN takes its rates from `ip link`; every other back-end takes them here
        kwargs["bitrate"] = config.bitrate
    if config.fd:
        kwargs["fd"] = True
        if config.interface != "socketcan":
            kwargs["data_bitrate"] = config.data_bitrate
    kwargs.update(config.options)
    try:
        bus = can.Bus(**kwargs)
    except (can.CanError, OSError, ValueError, TypeError, ImportError) as exc:
        raise BusError(f"cannot open {config.interface}:{config.channel}: {exc}") from exc
    if config.receive_buffer_bytes is not None:
        try:
            set_receive_buffer(bus, config.receive_buffer_bytes)
        except BaseException:
            bus.shutdown()
            raise
    return bus


def set_receive_buffer(bus: can.BusABC, size: int) -> int:
    """Set SO_RCVBUF of a SocketCAN bus's socket; returns the size the kernel reports.

    The kernel caps SO_RCVBUF at net.core.rmem_max; a privileged process (CAP_NET_ADMIN)
    is allowed more through SO_RCVBUFFORCE, which is tried when the cap bites. The
    kernel reports twice the size asked for (its bookkeeping overhead).
    """
    sock = getattr(bus, "socket", None)
    if not isinstance(sock, socket.socket):
        raise BusError(f"{type(bus).__name__} has no socket for a receive buffer")
    try:
        sock.setsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF, size)
        effective = int(sock.getsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF))
        if effective < 2 * size:
            with contextlib.suppress(PermissionError):  # unprivileged: rmem_max stays
                sock.setsockopt(socket.SOL_SOCKET, SO_RCVBUFFORCE, size)
            effective = int(sock.getsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF))
    except OSError as exc:
        raise BusError(f"cannot set the receive buffer to {size} bytes: {exc}") from exc
    if effective < 2 * size:
        log.warning("receive buffer capped by net.core.rmem_max", extra={
            "requested_bytes": size, "effective_bytes": effective})
    return effective


class IsoTpLink:
    """One host-side ISO-TP channel on the transport's bus (counts the frames it sends)."""

    def __init__(self, transport: CanTransport, txid: int, rxid: int, *, fd: bool,
                 error_handler: Callable[[Exception], None] | None = None,
                 timeout_s: float = ISOTP_TIMEOUT_S) -> None:
        self.stack = FilteredNotifierStack(
            transport.bus, transport.notifier, txid=txid, rxid=rxid, fd=fd,
            send=transport.send, error_handler=error_handler, timeout_s=timeout_s,
        )
        self.stack.start()

    @property
    def frames_sent(self) -> int:
        return int(self.stack.frames_sent)

    def send(self, payload: bytes) -> None:
        self.stack.send(payload)

    def transmitting(self) -> bool:
        return bool(self.stack.transmitting())

    @property
    def flow_control_since_send_ns(self) -> int | None:
        """When (host monotonic ns, notifier thread) the first flow control since the
        latest send() arrived; None: none yet."""
        return self.stack.flow_control_since_send_ns

    def close(self) -> None:
        self.stack.stop()


class _Router(can.Listener):
    """Runs in the notifier thread: records, routes by node id, reports bus errors."""

    def __init__(self, transport: CanTransport) -> None:
        self._transport = transport

    def on_message_received(self, msg: can.Message) -> None:
        transport = self._transport
        transport.frames_received += 1
        transport._record(msg)
        if msg.is_error_frame:
            transport._on_error_frame(msg)
            return
        if msg.is_extended_id or msg.is_remote_frame:
            return
        base, node_id = split_id(msg.arbitration_id)
        if base in _HOST_BASES or base in _ISOTP_BOARD_BASES:
            return  # the ISO-TP stacks have their own listeners
        sink = transport._sinks.get(node_id)
        if sink is not None:
            sink[0](msg)

    def on_error(self, exc: Exception) -> None:
        self._transport._report(BusError(f"CAN receive failed: {exc}"))
        time.sleep(RECV_ERROR_BACKOFF_S)


class CanTransport:
    """One bus + one notifier shared by the clients of the boards on it."""

    def __init__(self, bus: can.BusABC, *, log_path: Path | None = None,
                 log_max_bytes: int | None = None, owns_bus: bool = False) -> None:
        self.bus = bus
        self._owns_bus = owns_bus
        self._lock = threading.Lock()
        self._send_lock = threading.Lock()
        self._sinks: dict[int, tuple[FrameSink, ErrorSink]] = {}
        self._links: list[IsoTpLink] = []
        self.recorder: BusRecorder | None = None
        if log_path is not None:
            self.recorder = BusRecorder(Path(log_path), max_bytes=log_max_bytes)
        self.frames_sent = 0
        self.frames_received = 0
        self.error_frames = 0
        self.last_error: BusError | None = None
        self._closed = False
        self.notifier = can.Notifier(bus, [_Router(self)], timeout=NOTIFIER_POLL_S)

    @classmethod
    def open(cls, config: BusConfig) -> CanTransport:
        """Open the configured bus and own it (closed with the transport): the one place
        the host creates a ``can.Bus``. BusError when it cannot be opened or recorded."""
        bus = open_bus(config)
        try:
            return cls(bus, log_path=config.log_path, log_max_bytes=config.log_max_bytes,
                       owns_bus=True)
        except BaseException:
            bus.shutdown()
            raise

    @property
    def closed(self) -> bool:
        return self._closed

    def attach(self, node_id: int, on_frame: FrameSink, on_error: ErrorSink) -> None:
        """Route frames of ``node_id`` to ``on_frame`` (called in the notifier thread)."""
        frame_id(0, node_id)  # validates the node id
        with self._lock:
            if node_id in self._sinks:
                raise ProtocolError(f"node {node_id} already has a client on this bus")
            self._sinks = {**self._sinks, node_id: (on_frame, on_error)}

    def detach(self, node_id: int) -> None:
        with self._lock:
            self._sinks = {k: v for k, v in self._sinks.items() if k != node_id}

    def send(self, msg: can.Message) -> None:
        """Send one frame (and record it, stamped with its send time, as transmitted);
        failures become :class:`BusError`."""
        if self._closed:
            raise BusError("transport is closed")
        try:
            # the event loop and the ISO-TP threads send; not every back-end is
            # thread-safe (python-can-remote writes one websocket). Held for one frame.
            with self._send_lock:
                self.bus.send(msg)
                sent_at = time.time()
        except (can.CanError, OSError, ValueError) as exc:
            raise BusError(f"CAN send failed: {exc}") from exc
        self.frames_sent += 1
        recorder = self.recorder
        if recorder is not None:
            recorder.record(can.Message(
                timestamp=sent_at, arbitration_id=msg.arbitration_id, data=msg.data,
                is_extended_id=msg.is_extended_id, is_remote_frame=msg.is_remote_frame,
                is_fd=msg.is_fd, bitrate_switch=msg.bitrate_switch, is_rx=False,
                channel=msg.channel))

    def _record(self, msg: can.Message) -> None:
        recorder = self.recorder
        if recorder is not None:
            recorder.record(msg)

    def isotp_link(self, node_id: int, *, fd: bool,
                   error_handler: Callable[[Exception], None] | None = None,
                   timeout_s: float = ISOTP_TIMEOUT_S) -> IsoTpLink:
        """A host-side ISO-TP channel to board ``node_id`` (its classic or FD identifiers)."""
        host_to_board, board_to_host = isotp_ids(fd=fd)
        link = IsoTpLink(
            self, frame_id(host_to_board, node_id), frame_id(board_to_host, node_id), fd=fd,
            error_handler=error_handler, timeout_s=timeout_s,
        )
        self._links.append(link)
        return link

    def release_link(self, link: IsoTpLink) -> None:
        link.close()
        if link in self._links:
            self._links.remove(link)

    def _on_error_frame(self, msg: can.Message) -> None:
        self.error_frames += 1
        if msg.arbitration_id & CAN_ERR_BUSOFF:
            self._report(BusOff("CAN controller is bus-off"))

    def _report(self, error: BusError) -> None:
        self.last_error = error
        for _, on_error in list(self._sinks.values()):
            on_error(error)

    def close(self) -> None:
        """Stop the notifier and the ISO-TP stacks, close the recorder and an owned bus."""
        if self._closed:
            return
        self._closed = True
        for link in list(self._links):
            link.close()
        self._links.clear()
        self.notifier.stop(timeout=2.0)
        if self.recorder is not None:
            self.recorder.close()
            self.recorder = None
        if self._owns_bus:
            self.bus.shutdown()

    def __enter__(self) -> CanTransport:
        return self

    def __exit__(self, *exc_info: object) -> None:
        self.close()
