"""Zenoh settings, key expressions and the session configuration built from them."""

from __future__ import annotations

import json
from pathlib import Path

import pytest
import zenoh
from pydantic import ValidationError

from piezo_ilc.service.zenoh_api.endpoints import DEFAULT_ENDPOINT
from piezo_ilc.service.zenoh_api.errors import DaemonUnreachable, ZenohConfigError
from piezo_ilc.service.zenoh_api.keys import KeySpace, check_actuator_name
from piezo_ilc.service.zenoh_api.session import SessionRole, open_session, zenoh_config
from piezo_ilc.service.zenoh_api.settings import ZenohSettings
from tests.conftest import free_tcp_port


def value(config: zenoh.Config, key: str) -> object:
    """A configuration entry as a Python value (get_json returns JSON text)."""
    return json.loads(config.get_json(key))


def test_defaults_are_loopback_without_scouting_or_gossip() -> None:
    config = zenoh_config(ZenohSettings(), SessionRole.DAEMON)
    assert value(config, "listen/endpoints") == [DEFAULT_ENDPOINT]
    assert value(config, "connect/endpoints") == []
    assert value(config, "scouting/multicast/enabled") is False
    assert value(config, "scouting/gossip/enabled") is False
    assert value(config, "mode") == "peer"


def test_operator_session_connects_to_the_daemon_and_listens_nowhere() -> None:
    settings = ZenohSettings(listen=["tcp/127.0.0.1:7500"])
    config = zenoh_config(settings, SessionRole.OPERATOR)
    assert value(config, "listen/endpoints") == []
    assert value(config, "connect/endpoints") == ["tcp/127.0.0.1:7500"]
    assert value(config, "connect/exit_on_failure") is True
    override = zenoh_config(settings, SessionRole.OPERATOR, ["tcp/127.0.0.1:7600"])
    assert value(override, "connect/endpoints") == ["tcp/127.0.0.1:7600"]


@pytest.mark.parametrize(
    "fields",
    [
        {"listen": ["127.0.0.1:7447"]},
        {"connect": ["tcp/ 127.0.0.1:7447"]},
        {"mode": "broker"},
        {"prefix": "piezo/*"},
        {"prefix": ""},
        {"connect_timeout_s": 0},
        {"commands": "some"},
        {"scouting": True},
    ],
)
def test_bad_settings_are_refused(fields: dict[str, object]) -> None:
    with pytest.raises(ValidationError):
        ZenohSettings.model_validate(fields)


def test_base_config_file_is_used_and_endpoints_stay_explicit(tmp_path: Path) -> None:
    base = tmp_path / "zenoh.json5"
    base.write_text(
        '{ // a router deployment\n  mode: "router",\n'
        "  transport: { link: { tx: { lease: 12345 } } } }\n"
    )
    settings = ZenohSettings(config_file=base, listen=["tcp/127.0.0.1:7501"])
    config = zenoh_config(settings, SessionRole.DAEMON)
    assert value(config, "transport/link/tx/lease") == 12345
    assert value(config, "mode") == "peer"  # the settings win over the base file
    assert value(config, "listen/endpoints") == ["tcp/127.0.0.1:7501"]
    broken = tmp_path / "broken.json5"
    broken.write_text("{ mode: ")
    with pytest.raises(ZenohConfigError, match=r"broken\.json5"):
        zenoh_config(ZenohSettings(config_file=broken), SessionRole.DAEMON)
    with pytest.raises(ZenohConfigError):
        zenoh_config(ZenohSettings(config_file=tmp_path / "missing.json5"), SessionRole.DAEMON)


def test_unreachable_daemon_is_a_clear_error_not_a_hang() -> None:
    port = free_tcp_port()  # nothing listens there
    settings = ZenohSettings(connect=[f"tcp/127.0.0.1:{port}"], connect_timeout_s=0.5)
    with pytest.raises(DaemonUnreachable, match=f"127.0.0.1:{port}"):
        open_session(settings, SessionRole.OPERATOR)


def test_key_space() -> None:
    keys = KeySpace("lab/piezo")
    assert keys.command("x", "start") == "lab/piezo/x/cmd/start"
    assert keys.commands("x") == "lab/piezo/x/cmd/*"
    assert keys.all_of("status") == "lab/piezo/*/status"
    assert keys.actuator_of("lab/piezo/x-2/trial") == "x-2"
    for foreign in ("piezo/x/trial", "lab/piezo/_daemon/abc"):
        with pytest.raises(ValueError):
            keys.actuator_of(foreign)
    assert check_actuator_name("axis_1") == "axis_1"
    for bad in ("a/b", "*", "$x", "", "@x", "_daemon"):
        with pytest.raises(ValueError):
            check_actuator_name(bad)


def test_settings_round_trip_json() -> None:
    settings = ZenohSettings(connect=["tls/router.lab:7447"], commands="read-only")
    again = ZenohSettings.model_validate(json.loads(settings.model_dump_json()))
    assert again == settings


def test_cli_connection_settings_from_a_daemon_config(tmp_path: Path) -> None:
    import argparse

    from piezo_ilc.service.cli.operator_cmd import settings_from_args

    toml = tmp_path / "daemon.toml"
    toml.write_text(
        '[zenoh]\nlisten = ["tcp/127.0.0.1:7600"]\nprefix = "lab"\ncommands = "read-only"\n'
        '[[actuators]]\nname = "x"\n[actuators.bus]\ninterface = "virtual"\nchannel = "c"\n'
    )
    args = argparse.Namespace(config=toml, prefix=None, zenoh_config=None, connect=None)
    settings = settings_from_args(args)
    assert settings.prefix == "lab" and settings.listen == ["tcp/127.0.0.1:7600"]
    operator = zenoh_config(settings, SessionRole.OPERATOR)
    assert value(operator, "connect/endpoints") == ["tcp/127.0.0.1:7600"]
    args.connect, args.prefix = ["tcp/127.0.0.1:7700"], "other"
    overridden = settings_from_args(args)
    assert overridden.connect == ["tcp/127.0.0.1:7700"] and overridden.prefix == "other"
