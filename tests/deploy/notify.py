"""A fake systemd notification socket and a logfmt reader for the deployment tests."""

from __future__ import annotations

import json
import re
import socket
from pathlib import Path
from types import TracebackType
from typing import Any, Self

_PAIR = re.compile(r'([A-Za-z_][A-Za-z0-9_.\-]*)=("(?:[^"\\]|\\.)*"|[^\s"]*)(?:\s+|$)')


def parse_logfmt(line: str) -> dict[str, Any]:
    """The pairs of one logfmt line; ValueError when any part of it is not a pair."""
    fields: dict[str, Any] = {}
    position = 0
    while position < len(line):
        match = _PAIR.match(line, position)
        if match is None:
            raise ValueError(f"not logfmt at column {position}: {line!r}")
        key, raw = match.groups()
        fields[key] = json.loads(raw) if raw.startswith('"') else raw
        position = match.end()
    return fields


class FakeNotifySocket:
    """What systemd listens on for sd_notify(3): an AF_UNIX datagram socket."""

    def __init__(self, path: Path | None = None, abstract_name: str | None = None) -> None:
        self.sock = socket.socket(socket.AF_UNIX, socket.SOCK_DGRAM)
        if abstract_name is not None:
            self.sock.bind("\0" + abstract_name)
            self.address = "@" + abstract_name
        else:
            assert path is not None
            self.sock.bind(str(path))
            self.address = str(path)

    def receive(self, timeout_s: float) -> dict[str, str]:
        """The next message as its ``KEY=value`` lines."""
        self.sock.settimeout(timeout_s)
        data = self.sock.recv(4096).decode("utf-8")
        return dict(line.split("=", 1) for line in data.splitlines() if line)

    def close(self) -> None:
        self.sock.close()

    def __enter__(self) -> Self:
        return self

    def __exit__(
        self,
        kind: type[BaseException] | None,
        value: BaseException | None,
        traceback: TracebackType | None,
    ) -> None:
        self.close()
