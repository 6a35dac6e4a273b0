"""Timeouts of the host driver, each with its why (table: ``drivers/protocol/PROTOCOL.md``).

:class:`ClientTimeouts` holds the ones a slow host may raise; ``drivers.client``
re-exports all of them.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

from piezo_ilc.drivers.errors import ProtocolError
from piezo_ilc.drivers.protocol.isotp_stack import ISOTP_TIMEOUT_S

# The board heartbeats at 20 Hz; 2 s is 40 periods, enough for a board still booting.
CONNECT_TIMEOUT_S = 2.0
# No STATUS for 20 heartbeat periods means the board is gone (tolerant of a loaded host).
BOARD_SILENT_TIMEOUT_S = 1.0
# The board acknowledges within one 10 ms control tick; 1 s covers a loaded machine.
COMMAND_ACK_TIMEOUT_S = 1.0
# Table upload: fixed allowance for the board's verdict plus a per-frame allowance (a
# Python ISO-TP stack moves a few thousand frames per second; 5 ms each is generous).
UPLOAD_BASE_TIMEOUT_S = 3.0
UPLOAD_PER_FRAME_TIMEOUT_S = 0.005
# A transfer cut short ends when the ISO-TP flow-control timeout (1 s) fires; the stack
# checks its timers between reads, late on a loaded machine: allow 5 s.
ISOTP_IDLE_TIMEOUT_S = 5.0
# A selection waits for its switch angle: the client allows the time f_alpha needs to get
# there plus this margin (10 s: a whole cycle at 0.1 Hz).
ACTIVATION_TIMEOUT_S = 10.0
# After ACCEPTED, a heartbeat showing the bank must follow: 10 heartbeat periods.
UPLOAD_CONFIRM_TIMEOUT_S = 0.5
# How often the supervisor looks for a silent board.
SUPERVISOR_PERIOD_S = 0.05
# A STATUS whose board time is this much earlier than the previous one means a restart.
RESET_DETECTION_S = 0.5


@dataclass(frozen=True)
class ClientTimeouts:
    """The client's timeouts [s]; defaults are the module constants (see their why).

    Raise them for a slow host (an unaccelerated VM), never to hide a board fault.
    """

    connect_s: float = CONNECT_TIMEOUT_S
    board_silent_s: float = BOARD_SILENT_TIMEOUT_S
    command_ack_s: float = COMMAND_ACK_TIMEOUT_S
    upload_base_s: float = UPLOAD_BASE_TIMEOUT_S
    upload_per_frame_s: float = UPLOAD_PER_FRAME_TIMEOUT_S
    activation_s: float = ACTIVATION_TIMEOUT_S
    upload_confirm_s: float = UPLOAD_CONFIRM_TIMEOUT_S
    isotp_s: float = ISOTP_TIMEOUT_S  # flow-control / consecutive-frame timeout

    def __post_init__(self) -> None:
        for name, value in vars(self).items():
            if not (isinstance(value, int | float) and math.isfinite(value) and value > 0):
                raise ProtocolError(f"timeout {name} must be a positive number, got {value!r}")
