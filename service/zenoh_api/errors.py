"""Exceptions of the Zenoh layer (one hierarchy, builtins as second bases where apt)."""

from __future__ import annotations

import re

# Zenoh's messages end in the Rust source location (" at /root/.cargo/...rs:388.") and
# wrap details in debug notation; neither means anything to an operator.
_RUST_LOCATION = re.compile(r"\s+at\s+\S+\.rs:\d+\.?")


_SERDE_MESSAGE = re.compile(
    r'Message \{ msg: "(?P<msg>.*)", location: Some\(Location \{ line: (?P<line>\d+), '
    r"column: (?P<column>\d+) \}\) \}"
)
_PEST_MESSAGE = re.compile(r"-->\s*(?P<line>\d+):(?P<column>\d+).*?=\s*(?P<msg>[^\n]+)", re.S)


def plain_zenoh_error(exc: BaseException) -> str:
    """Zenoh's error text on one line, without Rust source locations and debug notation."""
    text = _RUST_LOCATION.sub("", str(exc))
    for pattern in (_SERDE_MESSAGE, _PEST_MESSAGE):
        found = pattern.search(text)
        if found:
            where = f"line {found['line']}, column {found['column']}"
            text = f"{text[: found.start()]}{found['msg']} ({where})"
    text = re.sub(r"\[?Single\(([^)]*)\)\]?", r"\1", text)
    text = " ".join(text.replace("`", "'").split())
    return text.replace("[", "").replace("]", "").strip().rstrip(".")


def address_in_use(exc: BaseException) -> bool:
    """Whether Zenoh could not listen because another process holds the endpoint."""
    return "Address already in use" in str(exc)


class ZenohApiError(Exception):
    """Base of every error raised by :mod:`service.zenoh_api`."""


class ZenohConfigError(ZenohApiError, ValueError):
    """The Zenoh settings or the base Zenoh configuration file cannot be used."""


class SessionOpenFailed(ZenohApiError, ConnectionError):
    """Zenoh refused to open the session (endpoint in use, bad TLS files, ...)."""


class DaemonUnreachable(SessionOpenFailed):
    """The operator session could not connect to any of the given endpoints in time."""


class NoReply(ZenohApiError, TimeoutError):
    """A query got no answer in time (no daemon serves that key, or it is busy)."""


class UnknownActuator(ZenohApiError, LookupError):
    """No running daemon announces the actuator (liveliness token absent)."""

    def __init__(self, actuator: str, known: list[str]) -> None:
        self.actuator = actuator
        self.known = known
        listing = ", ".join(known) if known else "none"
        super().__init__(f"no daemon announces actuator {actuator!r} (actuators alive: {listing})")


class MalformedReply(ZenohApiError, ValueError):
    """A reply or a sample did not parse as the payload model it should carry."""


class ConflictingReplies(ZenohApiError, LookupError):
    """More than one Zenoh node answered a query meant for one daemon.

    Either two daemons serve the same actuator name, or another process impersonates the
    daemon; no reply is trusted (docs/operator.md, "Access control").
    """

    def __init__(self, selector: str, responders: list[str]) -> None:
        self.selector = selector
        self.responders = responders
        super().__init__(
            f"{len(responders)} different Zenoh nodes answered {selector} "
            f"({', '.join(responders)}): refusing every reply. Two daemons serve that "
            "actuator, or a process impersonates the daemon; use the access-control "
            "configuration of deploy/zenoh"
        )


class QueryRefused(ZenohApiError, ValueError):
    """The daemon answered a read query with an error reply (bad parameter, no data)."""

    def __init__(self, reason: str) -> None:
        super().__init__(reason)
        self.reason = reason
