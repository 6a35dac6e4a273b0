"""The daemon's timeouts and retry periods, each with the reason for its value.

The board driver has its own (``drivers.timeouts``: heartbeat silence, acknowledgements,
uploads); these bound what the daemon itself waits for.
"""

from __future__ import annotations

CONNECT_TIMEOUT_S = 5.0  # opening a session includes the first heartbeat from the board
PROBE_TIMEOUT_S = 1.0  # a live board acknowledges a command well within this
HALT_TIMEOUT_S = 2.0  # a board that does not acknowledge stop within this is treated as lost
ESTOP_TIMEOUT_S = 1.0  # e-stop must not wait on a dead board; the board watchdog covers it
TRIAL_SLACK_S = 5.0  # extra time a trial may take beyond 2x its planned duration
RECOVERY_FIRST_RETRY_S = 0.5  # first probe of a faulted axis's board: a reset takes ~this
RECOVERY_MAX_RETRY_S = 10.0  # probes back off to this, so a board away for hours costs little
LEARNING_SHUTDOWN_TIMEOUT_S = 10.0  # a child still learning when the daemon stops
ORPHAN_POLL_S = 0.5  # how soon an orphaned learning child (daemon killed -9) exits
LEDGER_BUSY_TIMEOUT_S = 10.0  # another process (report, CLI history) may hold a read lock
TELEMETRY_SILENCE_S = 0.25  # the board streams every 10 ms tick: 25 ticks of nothing while
# the position loop runs means it no longer sees what it controls (halt, fault)
UPLOAD_TIMEOUT_S = 30.0  # a table upload over ISO-TP while walking: seconds on a busy host
SWITCH_SLACK_S = 1.0  # a bank switch while walking at f waits at most 1/f for the cycle
SWITCH_TIMEOUT_S = UPLOAD_TIMEOUT_S + SWITCH_SLACK_S  # upload, then a switch at once
# boundary; beyond that, this much for the heartbeat that reports it on a busy host
