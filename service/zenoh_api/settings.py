"""Zenoh settings of the daemon and the CLI (loopback, no scouting, no gossip by default)."""

from __future__ import annotations

import re
from enum import StrEnum
from pathlib import Path

from pydantic import BaseModel, ConfigDict, Field, field_validator

from piezo_ilc.service.zenoh_api.endpoints import DEFAULT_ENDPOINT

# Zenoh endpoints look like "<protocol>/<address>" (tcp/127.0.0.1:7447, tls/host:7447,
# quic/..., unixsock-stream/...); checked here so a typo fails at load time, not at open.
ENDPOINT_PATTERN = r"^[a-z][a-z0-9\-]*/\S+$"


class CommandAccess(StrEnum):
    """Which operator commands a deployment answers."""

    FULL = "full"  # every command
    READ_ONLY = "read-only"  # status, history; motion and set commands refused with a reason
    DISABLED = "disabled"  # no command queryables at all (status and history still answered)


class ZenohSettings(BaseModel):
    """The ``[zenoh]`` table of the daemon configuration, also used by the CLI."""

    model_config = ConfigDict(extra="forbid")

    mode: str = Field("peer", pattern="^(peer|client|router)$")
    listen: list[str] = Field(
        default_factory=lambda: [DEFAULT_ENDPOINT],
        description="endpoints the daemon listens on (the CLI connects to one of them)",
    )
    connect: list[str] = Field(
        default_factory=list, description="endpoints to connect to, e.g. a Zenoh router"
    )
    multicast_scouting: bool = False
    gossip: bool = False
    prefix: str = Field("piezo", pattern=r"^[A-Za-z0-9_\-]+(/[A-Za-z0-9_\-]+)*$")
    commands: CommandAccess = CommandAccess.FULL
    connect_timeout_s: float = Field(
        3.0, gt=0.0, le=300.0, description="how long opening a session waits for `connect`"
    )
    config_file: Path | None = Field(
        None, description="a Zenoh JSON5 configuration (router, TLS, user/password) used as base"
    )

    @field_validator("listen", "connect")
    @classmethod
    def _endpoints_well_formed(cls, endpoints: list[str]) -> list[str]:
        for endpoint in endpoints:
            if not re.match(ENDPOINT_PATTERN, endpoint):
                raise ValueError(
                    f"bad Zenoh endpoint {endpoint!r}: expected <protocol>/<address>, "
                    f"e.g. {DEFAULT_ENDPOINT}"
                )
        return endpoints
