"""Key expressions of the operator surface, built in one place.

Layout under a prefix (default ``piezo``)::

    <prefix>/<actuator>/status        put, a few Hz; also a queryable (latest status)
    <prefix>/<actuator>/trial         put, one per finished trial
    <prefix>/<actuator>/waveform      put on every table change; also a queryable (latest)
    <prefix>/<actuator>/telemetry     put, decimated live samples
    <prefix>/<actuator>/cmd/<name>    queryable: start stop pause resume abort estop set
                                      clear_fault move jog hold zero
    <prefix>/<actuator>/history       queryable: ?limit=N latest trials from the ledger
    <prefix>/<actuator>/alive         liveliness token per actuator
    <prefix>/_daemon/<daemon-id>      liveliness token per running daemon
"""

from __future__ import annotations

import re
from dataclasses import dataclass

# An actuator name is one key-expression chunk without wildcards or the verbatim marker.
ACTUATOR_NAME_PATTERN = re.compile(r"^[A-Za-z0-9][A-Za-z0-9_\-]*$")
DAEMON_CHUNK = "_daemon"


def check_actuator_name(name: str) -> str:
    """Return ``name`` if it can be one key-expression chunk, else raise ValueError."""
    if not ACTUATOR_NAME_PATTERN.match(name):
        raise ValueError(
            f"actuator name {name!r} cannot be a Zenoh key chunk "
            "(letters, digits, '_' and '-', starting with a letter or digit)"
        )
    return name


@dataclass(frozen=True)
class KeySpace:
    """All key expressions under one prefix."""

    prefix: str = "piezo"

    def status(self, actuator: str) -> str:
        return f"{self.prefix}/{actuator}/status"

    def trial(self, actuator: str) -> str:
        return f"{self.prefix}/{actuator}/trial"

    def waveform(self, actuator: str) -> str:
        return f"{self.prefix}/{actuator}/waveform"

    def telemetry(self, actuator: str) -> str:
        return f"{self.prefix}/{actuator}/telemetry"

    def command(self, actuator: str, name: str) -> str:
        return f"{self.prefix}/{actuator}/cmd/{name}"

    def commands(self, actuator: str) -> str:
        """Every command of one actuator (one queryable answers them all)."""
        return f"{self.prefix}/{actuator}/cmd/*"

    def history(self, actuator: str) -> str:
        return f"{self.prefix}/{actuator}/history"

    def alive(self, actuator: str) -> str:
        return f"{self.prefix}/{actuator}/alive"

    def daemon_alive(self, daemon_id: str) -> str:
        return f"{self.prefix}/{DAEMON_CHUNK}/{daemon_id}"

    def all_of(self, topic: str) -> str:
        """``topic`` (status, trial, waveform, telemetry, alive) of every actuator."""
        return f"{self.prefix}/*/{topic}"

    def actuator_of(self, key: str) -> str:
        """The actuator chunk of a key under this prefix (ValueError for a foreign key)."""
        head = self.prefix + "/"
        if not key.startswith(head):
            raise ValueError(f"key {key!r} is not under prefix {self.prefix!r}")
        actuator = key[len(head) :].split("/", 1)[0]
        if not actuator or actuator == DAEMON_CHUNK:
            raise ValueError(f"key {key!r} names no actuator")
        return actuator
