"""ISO-TP settings of the table transfer, shared by host and board, and a notifier-based
stack that only sees its own identifier.

can-isotp's ``NotifierBasedCanStack`` copies every bus frame into its reader, and its
receive loop keeps reading while frames keep coming: on a bus carrying telemetry at
1-10 kHz it would never get to its flow-control timeout. Filtering on the receive id in
the notifier thread keeps the stack's loop idle except for its own frames.
"""

from __future__ import annotations

import time
from collections.abc import Callable
from typing import Any

import can
import isotp

from piezo_ilc.drivers.protocol.constants import ISOTP_MAX_FRAME_SIZE

# The receiver asks for a flow control every 32 frames: a sender never floods a SocketCAN
# queue, and a lost receiver is noticed within one block.
ISOTP_BLOCKSIZE = 32
# Flow-control / consecutive-frame timeout of the stack (can-isotp's default): the peer
# answers a block within milliseconds; a second means it is gone.
ISOTP_TIMEOUT_S = 1.0
# Every frame is padded to the full 8 (classic) or 64 (FD) bytes with the ISO 15765-2
# default padding byte, so each ISO-TP identifier has one frame length and a DBC tool
# (cantools decode, strict) decodes every frame, the last of a transfer included.
ISOTP_PADDING = 0xCC


def isotp_params(*, fd: bool, timeout_s: float = ISOTP_TIMEOUT_S) -> dict[str, Any]:
    """Stack parameters: 8- or 64-byte frames, padded, payloads above 4095 bytes enabled."""
    return {
        "tx_data_length": 64 if fd else 8,
        "tx_data_min_length": 64 if fd else 8,
        "tx_padding": ISOTP_PADDING,
        "can_fd": fd,
        "bitrate_switch": fd,
        "max_frame_size": ISOTP_MAX_FRAME_SIZE,
        "blocksize": ISOTP_BLOCKSIZE,
        "stmin": 0,
        "rx_flowcontrol_timeout": round(timeout_s * 1000),
        "rx_consecutive_frame_timeout": round(timeout_s * 1000),
        "blocking_send": False,
    }


class FilteredNotifierStack(isotp.NotifierBasedCanStack):
    """NotifierBasedCanStack that ignores every frame but its receive id."""

    def __init__(self, bus: can.BusABC, notifier: can.Notifier, *, txid: int, rxid: int,
                 fd: bool, send: Callable[[can.Message], None],
                 error_handler: Callable[[Exception], None] | None = None,
                 timeout_s: float = ISOTP_TIMEOUT_S) -> None:
        super().__init__(
            bus, notifier,
            address=isotp.Address(isotp.AddressingMode.Normal_11bits, txid=txid, rxid=rxid),
            error_handler=error_handler, params=isotp_params(fd=fd, timeout_s=timeout_s),
        )
        self._rxid = rxid
        self.frames_sent = 0
        # host monotonic ns of the first flow control received since the latest send()
        # (stamped in the notifier thread, in bus order with the other listeners' frames)
        self.flow_control_since_send_ns: int | None = None

        def counting_send(msg: isotp.CanMessage) -> None:
            self.frames_sent += 1
            send(can.Message(arbitration_id=msg.arbitration_id, data=msg.data,
                             is_extended_id=False, is_fd=msg.is_fd,
                             bitrate_switch=msg.bitrate_switch))

        self.txfn = counting_send

    def send(self, *args: Any, **kwargs: Any) -> None:
        self.flow_control_since_send_ns = None
        super().send(*args, **kwargs)

    def _on_message_received(self, msg: can.Message) -> None:
        if msg.arbitration_id == self._rxid and not msg.is_extended_id:
            if msg.data and msg.data[0] >> 4 == 3 and self.flow_control_since_send_ns is None:
                self.flow_control_since_send_ns = time.monotonic_ns()
            super()._on_message_received(msg)
