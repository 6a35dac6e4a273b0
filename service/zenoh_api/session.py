"""Opening Zenoh sessions from :class:`ZenohSettings`, for the daemon and for operators."""

from __future__ import annotations

import json
from collections.abc import Sequence
from enum import StrEnum

import zenoh

from piezo_ilc.service.zenoh_api.errors import (
    DaemonUnreachable,
    SessionOpenFailed,
    ZenohConfigError,
    address_in_use,
    plain_zenoh_error,
)
from piezo_ilc.service.zenoh_api.settings import ZenohSettings


class SessionRole(StrEnum):
    """Who opens the session: the daemon (listens) or an operator tool (connects)."""

    DAEMON = "daemon"
    OPERATOR = "operator"


def zenoh_config(
    settings: ZenohSettings,
    role: SessionRole,
    connect: Sequence[str] | None = None,
) -> zenoh.Config:
    """Build the Zenoh configuration for ``role``.

    The optional ``settings.config_file`` (JSON5) is the base, for TLS, user/password
    and router settings; mode, endpoints and scouting from ``settings`` are applied on
    top, so the daemon configuration stays the one place that says where it listens.
    An operator session listens nowhere and connects to ``connect`` (default: the
    daemon's listen endpoints), failing fast when none answers.
    """
    try:
        config = (
            zenoh.Config.from_file(str(settings.config_file))
            if settings.config_file is not None
            else zenoh.Config()
        )
    except (zenoh.ZError, OSError, ValueError) as exc:
        raise ZenohConfigError(
            f"cannot read Zenoh configuration {settings.config_file}: {plain_zenoh_error(exc)}"
        ) from exc
    if role is SessionRole.DAEMON:
        mode = settings.mode
        listen = list(settings.listen)
        targets = list(settings.connect)
        # The daemon keeps retrying a router that is down rather than refusing to start.
        exit_on_failure = False
    else:
        mode = "client" if settings.mode == "client" else "peer"
        listen = []
        targets = list(connect) if connect else list(settings.connect or settings.listen)
        exit_on_failure = True
    if role is SessionRole.OPERATOR and not targets:
        raise ZenohConfigError("an operator session needs at least one endpoint to connect to")
    entries: dict[str, object] = {
        "mode": mode,
        "scouting/multicast/enabled": settings.multicast_scouting,
        "scouting/gossip/enabled": settings.gossip,
        "listen/endpoints": listen,
        "connect/endpoints": targets,
        "connect/timeout_ms": int(settings.connect_timeout_s * 1000),
        "connect/exit_on_failure": exit_on_failure,
    }
    for key, value in entries.items():
        try:
            config.insert_json5(key, json.dumps(value))
        except zenoh.ZError as exc:
            raise ZenohConfigError(
                f"Zenoh refused {key} = {value!r}: {plain_zenoh_error(exc)}"
            ) from exc
    return config


def open_session(
    settings: ZenohSettings,
    role: SessionRole,
    connect: Sequence[str] | None = None,
) -> zenoh.Session:
    """Open a session (blocking: the daemon calls it through ``asyncio.to_thread``)."""
    config = zenoh_config(settings, role, connect)
    try:
        return zenoh.open(config)
    except zenoh.ZError as exc:
        if role is SessionRole.OPERATOR:
            targets = ", ".join(connect or settings.connect or settings.listen)
            raise DaemonUnreachable(
                f"cannot reach a daemon at {targets} within {settings.connect_timeout_s:g} s: "
                "nothing listens there, or it refused the login (check --connect, and the "
                "user and password of --zenoh-config)"
            ) from exc
        listen = ", ".join(settings.listen) or "no endpoint"
        if address_in_use(exc):
            raise SessionOpenFailed(
                f"cannot listen on {listen}: the address is already in use "
                "(another piezo-ilc daemon or demo?)"
            ) from exc
        raise SessionOpenFailed(
            f"cannot open the Zenoh session (listen {listen}): {plain_zenoh_error(exc)}"
        ) from exc
