"""Zenoh settings of the daemon and the CLI (loopback, no scouting, no gossip by default)."""

from __future__ import annotations

from enum import StrEnum
from pathlib import Path

from pydantic import BaseModel, ConfigDict, Field

DEFAULT_ENDPOINT = "tcp/127.0.0.1:7447"


class CommandAccess(StrEnum):
    """Which operator commands a deployment answers."""

    FULL = "full"  # every command
    READ_ONLY = "read-only"  # status, history; motion and set commands refused with a reason
    DISABLED = "disabled"  # no command queryables at all


class ZenohSettings(BaseModel):
    model_config = ConfigDict(extra="forbid")

    mode: str = Field("peer", pattern="^(peer|client|router)$")
    listen: list[str] = Field(default_factory=lambda: [DEFAULT_ENDPOINT])
    connect: list[str] = Field(default_factory=list)
    multicast_scouting: bool = False
    gossip: bool = False
    prefix: str = Field("piezo", pattern=r"^[A-Za-z0-9_\-/]+$")
    commands: CommandAccess = CommandAccess.FULL
    config_file: Path | None = Field(
        None, description="a Zenoh JSON5 configuration (router, TLS, user/password) used as base"
    )
