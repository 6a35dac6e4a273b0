"""Structured logs: one event per line, its fields as logfmt pairs or one JSON object.

Every module logs through ``logging.getLogger(__name__)`` and passes its fields as
``extra``, never formatted into the message::

    log.info("trial recorded", extra={"axis": "x", "trial": 3, "rms_td_m": 1.2e-9})

gives (logfmt, the default)::

    ts=2026-12-15T10:00:00.123Z level=info logger=piezo_ilc.service.axis.runner
    msg="trial recorded" axis=x trial=3 rms_td_m=1.2e-09

Under systemd, when stderr is the journal (``JOURNAL_STREAM`` names its device and inode,
sd-daemon(3)), the timestamp is left to the journal and each line starts with the syslog
priority prefix (``<6>``), so ``journalctl -p warning`` filters by level. A process that
merely inherited the variable (a shell started by a service) keeps plain lines.
``extra`` keys must not be LogRecord attributes (``name``, ``msg``, ``args``, ...): logging
refuses those.
"""

from __future__ import annotations

import json
import logging
import math
import os
import sys
import time
from enum import StrEnum
from typing import Any, TextIO

# The attributes every LogRecord has; anything else on a record came in through ``extra``.
_STANDARD = frozenset(
    logging.LogRecord("", 0, "", 0, "", None, None).__dict__
) | {"message", "asctime", "taskName"}
_PRIORITY = {  # syslog priorities of sd-daemon(3) prefixes
    logging.DEBUG: 7,
    logging.INFO: 6,
    logging.WARNING: 4,
    logging.ERROR: 3,
    logging.CRITICAL: 2,
}


class LogFormat(StrEnum):
    LOGFMT = "logfmt"
    JSON = "json"


def event_fields(record: logging.LogRecord) -> dict[str, Any]:
    """The ``extra`` fields of a record, in the order they were given."""
    return {k: v for k, v in record.__dict__.items() if k not in _STANDARD}


def _logfmt_value(value: object) -> str:
    if isinstance(value, float) and math.isfinite(value):
        text = f"{value:.6g}"
    elif isinstance(value, bool):
        text = "true" if value else "false"
    elif value is None:
        text = "-"
    else:
        text = str(value)
    if text == "" or any(c in text for c in ' ="\\') or not text.isprintable():
        return json.dumps(text, ensure_ascii=False)
    return text


def _timestamp(created: float) -> str:
    seconds = time.strftime("%Y-%m-%dT%H:%M:%S", time.gmtime(created))
    return f"{seconds}.{int(created % 1 * 1000):03d}Z"


class LogfmtFormatter(logging.Formatter):
    """``ts=... level=... logger=... msg="..." key=value ...`` (journald: no ts, priority)."""

    def __init__(self, journald: bool = False) -> None:
        super().__init__()
        self.journald = journald

    def format(self, record: logging.LogRecord) -> str:
        pairs: list[tuple[str, object]] = []
        if not self.journald:
            pairs.append(("ts", _timestamp(record.created)))
        pairs += [
            ("level", record.levelname.lower()),
            ("logger", record.name),
            ("msg", record.getMessage()),
            *event_fields(record).items(),
        ]
        if record.exc_info:
            pairs.append(("exc", self.formatException(record.exc_info)))
        line = " ".join(f"{key}={_logfmt_value(value)}" for key, value in pairs)
        if self.journald:
            return f"<{_PRIORITY.get(record.levelno, 6)}>{line}"
        return line


class JsonFormatter(logging.Formatter):
    """One JSON object per line: ts, level, logger, msg, then the event's fields."""

    def format(self, record: logging.LogRecord) -> str:
        data: dict[str, Any] = {
            "ts": _timestamp(record.created),
            "level": record.levelname.lower(),
            "logger": record.name,
            "msg": record.getMessage(),
        }
        for key, value in event_fields(record).items():
            data.setdefault(key, value)
        if record.exc_info:
            data["exc"] = self.formatException(record.exc_info)
        return json.dumps(data, ensure_ascii=False, default=str)


def stderr_is_journal(stream: TextIO | None = None) -> bool:
    """Whether ``stream`` (default stderr) is the journal stream systemd connected."""
    expected = os.environ.get("JOURNAL_STREAM", "")
    device, _, inode = expected.partition(":")
    if not (device.isdigit() and inode.isdigit()):
        return False
    try:
        info = os.fstat((stream if stream is not None else sys.stderr).fileno())
    except (OSError, ValueError, AttributeError):  # closed, or not a real file (a test's)
        return False
    return (info.st_dev, info.st_ino) == (int(device), int(inode))


def configure_logging(
    level: str = "info",
    log_format: LogFormat | str = LogFormat.LOGFMT,
    stream: TextIO | None = None,
) -> logging.Handler:
    """Route every logger to one stderr handler in ``log_format`` (replaces earlier ones).

    Returns the handler, so a caller (a test) can remove it again.
    """
    chosen = LogFormat(log_format)
    handler = logging.StreamHandler(stream if stream is not None else sys.stderr)
    journald = stderr_is_journal(stream)
    handler.setFormatter(
        JsonFormatter() if chosen is LogFormat.JSON else LogfmtFormatter(journald=journald)
    )
    root = logging.getLogger()
    for old in list(root.handlers):
        if getattr(old, "_piezo_ilc", False):
            root.removeHandler(old)
    handler._piezo_ilc = True  # type: ignore[attr-defined]
    root.addHandler(handler)
    root.setLevel(level.upper())
    return handler
