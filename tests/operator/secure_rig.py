"""The shipped access-control configuration on loopback: credentials, roles, attackers.

The deploy/zenoh files are used as shipped; only the dictionary path (an absolute path
under /etc) and, for a wrong-password case, the password are replaced in a copy.
"""

from __future__ import annotations

import json
import re
from pathlib import Path

import zenoh

from tests.operator.rig import REPO

DEPLOY_ZENOH = REPO / "deploy" / "zenoh"
CONNECT_TIMEOUT_S = 1.5  # loopback: a refused login fails after this, not after 3 s


def credentials(tmp_path: Path) -> Path:
    """The example dictionary file (one user:password a line), copied."""
    path = tmp_path / "zenoh-users.txt"
    path.write_text((DEPLOY_ZENOH / "credentials.example.txt").read_text())
    return path


def password_of(user: str) -> str:
    for line in (DEPLOY_ZENOH / "credentials.example.txt").read_text().splitlines():
        name, _, password = line.partition(":")
        if name == user:
            return password
    raise KeyError(user)


def standalone_daemon_config(tmp_path: Path) -> Path:
    """deploy/zenoh/daemon-standalone.json5 with the dictionary in ``tmp_path``."""
    text = (DEPLOY_ZENOH / "daemon-standalone.json5").read_text()
    dictionary = credentials(tmp_path)
    patched = text.replace('"/etc/piezo-ilc/zenoh-users.txt"', json.dumps(str(dictionary)))
    assert patched != text, "the shipped file no longer names its dictionary"
    path = tmp_path / "zenoh-daemon.json5"
    path.write_text(patched)
    return path


def client_config(tmp_path: Path, role: str, password: str | None = None) -> Path:
    """deploy/zenoh/<role>-client.json5, optionally with another password."""
    text = (DEPLOY_ZENOH / f"{role}-client.json5").read_text()
    if password is not None:
        text = re.sub(r'password: "[^"]*"', f"password: {json.dumps(password)}", text)
    path = tmp_path / f"{role}-{password or 'ok'}.json5"
    path.write_text(text)
    return path


def raw_session(
    endpoint: str, user: str | None, password: str | None, mode: str = "client"
) -> zenoh.Session:
    """A plain Zenoh session as an attacker would open one (client mode is routed by the
    node it connects to; a peer's traffic is not forwarded to other peers)."""
    config = zenoh.Config()
    for key, value in {
        "mode": mode,
        "scouting/multicast/enabled": False,
        "scouting/gossip/enabled": False,
        "listen/endpoints": [],
        "connect/endpoints": [endpoint],
        "connect/timeout_ms": int(CONNECT_TIMEOUT_S * 1000),
        "connect/exit_on_failure": True,
    }.items():
        config.insert_json5(key, json.dumps(value))
    if user is not None:
        config.insert_json5(
            "transport/auth/usrpwd", json.dumps({"user": user, "password": password})
        )
    return zenoh.open(config)
