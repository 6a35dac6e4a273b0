"""Deployment files: the systemd unit, the Zenoh configurations, the CAN bring-up script."""

from __future__ import annotations

import configparser
import json
import shutil
import subprocess
from pathlib import Path

import pytest
import zenoh

from piezo_ilc.service.zenoh_api.session import SessionRole, zenoh_config
from piezo_ilc.service.zenoh_api.settings import ZenohSettings
from tests.operator.rig import REPO

DEPLOY = REPO / "deploy"


def test_systemd_unit_restarts_on_failure_as_a_dedicated_user() -> None:
    unit = configparser.ConfigParser(strict=False, interpolation=None)
    unit.optionxform = str  # type: ignore[assignment,method-assign]
    unit.read(DEPLOY / "piezo-ilc.service")
    service = unit["Service"]
    assert service["Restart"] == "on-failure"
    assert service["User"] == "piezo-ilc" and service["User"] != "root"
    assert service["ExecStart"].endswith("daemon --config /etc/piezo-ilc/piezo-ilc.toml")
    assert service["RestartPreventExitStatus"] == "2"  # bad configuration: do not loop
    assert "AF_CAN" in service["RestrictAddressFamilies"]
    sysusers = (DEPLOY / "piezo-ilc.sysusers.conf").read_text()
    assert any(line.split()[:2] == ["u", "piezo-ilc"] for line in sysusers.splitlines())


@pytest.mark.skipif(shutil.which("systemd-analyze") is None, reason="no systemd-analyze")
def test_systemd_accepts_the_unit() -> None:
    result = subprocess.run(
        ["systemd-analyze", "verify", str(DEPLOY / "piezo-ilc.service")],
        capture_output=True,
        text=True,
        timeout=60,
    )
    # The only complaint allowed on a development machine: the install path is absent.
    problems = [
        line
        for line in result.stderr.splitlines()
        if line.strip() and "is not executable" not in line
    ]
    assert problems == []


@pytest.mark.parametrize("name", ["router.json5", "daemon-client.json5"])
def test_zenoh_example_configs_are_valid_for_zenoh(name: str) -> None:
    # Zenoh rejects unknown keys, so a typo in a TLS or auth key fails here.
    config = zenoh.Config.from_file(str(DEPLOY / "zenoh" / name))
    assert json.loads(config.get_json("transport/auth/usrpwd/user"))
    assert json.loads(config.get_json("transport/link/tls/root_ca_certificate")).endswith(".pem")


def test_client_base_config_composes_with_the_settings() -> None:
    settings = ZenohSettings(
        mode="client",
        listen=[],
        connect=["tls/router.lab.example:7447"],
        config_file=DEPLOY / "zenoh" / "daemon-client.json5",
    )
    config = zenoh_config(settings, SessionRole.DAEMON)
    assert json.loads(config.get_json("mode")) == "client"
    assert json.loads(config.get_json("connect/endpoints")) == ["tls/router.lab.example:7447"]
    assert json.loads(config.get_json("transport/auth/usrpwd/user")) == "piezo-ilc"


def test_can_setup_script_parses_and_prints_usage() -> None:
    script = DEPLOY / "can-setup.sh"
    assert subprocess.run(["bash", "-n", str(script)], timeout=30).returncode == 0
    usage = subprocess.run(["bash", str(script)], capture_output=True, text=True, timeout=30)
    assert usage.returncode == 2
    for mode in ("classic", "fd", "vcan"):
        assert f"can-setup.sh {mode}" in usage.stdout


def test_can_setup_covers_classic_fd_and_vcan() -> None:
    text = Path(DEPLOY / "can-setup.sh").read_text()
    assert "type can bitrate" in text and "dbitrate" in text and "fd on" in text
    assert "type vcan" in text and "mtu 72" in text
