"""A fake systemd notification socket, a process run under it, and a logfmt reader."""

from __future__ import annotations

import json
import os
import re
import signal
import socket
import subprocess
import threading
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


class NotifiedProcess:
    """A command (the daemon) run as systemd runs a Type=notify service: with a fake
    ``$NOTIFY_SOCKET``, stderr on a pipe, optionally ``JOURNAL_STREAM`` naming that pipe.

    ``with NotifiedProcess(...) as run:`` starts it and waits for READY (``run.ready``);
    ``run.stop()`` sends SIGTERM, waits for STOPPING and the exit, and returns the
    STOPPING message; then ``run.returncode`` and ``run.stderr``. Leaving the block kills
    a process that is still running.
    """

    def __init__(self, command: list[str], notify_path: Path, *, cwd: Path,
                 env: dict[str, str], ready_timeout_s: float, journal: bool = False) -> None:
        self.command, self.notify_path, self.cwd = command, notify_path, cwd
        self.env = dict(env)
        self.ready_timeout_s, self.journal = ready_timeout_s, journal
        self.ready: dict[str, str] = {}
        self.returncode: int | None = None
        self._chunks: list[str] = []

    @property
    def stderr(self) -> str:
        self._reader.join(timeout=30)
        return "".join(self._chunks)

    def __enter__(self) -> Self:
        self.notify = FakeNotifySocket(self.notify_path)
        read_end, write_end = os.pipe()
        if self.journal:
            info = os.fstat(write_end)
            self.env["JOURNAL_STREAM"] = f"{info.st_dev}:{info.st_ino}"
        self.env["NOTIFY_SOCKET"] = self.notify.address
        try:
            self.process = subprocess.Popen(self.command, cwd=self.cwd, env=self.env,
                                            stdout=subprocess.DEVNULL, stderr=write_end)
        finally:
            os.close(write_end)
        stream = os.fdopen(read_end, encoding="utf-8", errors="replace")
        self._reader = threading.Thread(target=lambda: self._chunks.append(stream.read()),
                                        name="stderr-reader", daemon=True)
        self._reader.start()
        try:
            self.ready = self.notify.receive(self.ready_timeout_s)
        except BaseException:
            self.__exit__(None, None, None)
            raise
        return self

    def alive(self) -> bool:
        return self.process.poll() is None

    def stop(self, timeout_s: float = 60.0) -> dict[str, str]:
        self.process.send_signal(signal.SIGTERM)
        stopping = self.notify.receive(30.0)
        self.returncode = self.process.wait(timeout=timeout_s)
        return stopping

    def __exit__(
        self,
        kind: type[BaseException] | None,
        value: BaseException | None,
        traceback: TracebackType | None,
    ) -> None:
        if self.process.poll() is None:
            self.process.kill()
            self.process.wait()
        self.returncode = self.process.returncode
        self.notify.close()
