"""The demo runs classic CAN on request (issue 19): `--classic` reaches the embedded
configuration, for the board as for the daemon."""

from __future__ import annotations

from pathlib import Path

import pytest

from piezo_ilc.service.cli.demo_cmd import demo_config
from piezo_ilc.service.cli.main import build_parser


@pytest.mark.parametrize(("argv", "fd"), [([], True), (["--classic"], False)])
def test_demo_bus_follows_classic_flag(tmp_path: Path, argv: list[str], fd: bool) -> None:
    args = build_parser().parse_args(["demo", *argv])
    config = demo_config(tmp_path, "piezo-demo-classic-test", args)
    actuator = config.actuators[0]
    assert actuator.fd is fd and actuator.bus.fd is fd
    assert f'"fd": {"true" if fd else "false"}' in (tmp_path / "demo-config.json").read_text()
