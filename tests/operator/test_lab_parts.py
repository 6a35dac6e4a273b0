"""The parts of `piezo-ilc lab`, in-process: the loopback bus server, the configuration it
builds, and the commands it prints. The whole lab as a user runs it: test_lab_cmd.py."""

from __future__ import annotations

import argparse
import shutil
import socket
import sys
import uuid
from pathlib import Path

import can
import pytest

from piezo_ilc.service.cli import lab_cmd
from piezo_ilc.service.cli.bus_server import LOOPBACK_HOST, LoopbackBusServer, channel_url
from piezo_ilc.service.cli.main import build_parser
from piezo_ilc.service.config import ConfigError
from tests.conftest import free_tcp_port

RECEIVE_TIMEOUT_S = 10.0  # a frame through the websocket on two shared cores


def test_the_bus_server_listens_on_loopback_only_and_shares_the_channel() -> None:
    channel = f"lab-test-{uuid.uuid4().hex[:8]}"
    with LoopbackBusServer(channel, port=0) as server:
        assert server._server.server_address[0] == LOOPBACK_HOST  # not 0.0.0.0
        assert server.url == channel_url(server.port) == f"ws://127.0.0.1:{server.port}/"
        local = can.Bus(interface="virtual", channel=channel)
        remote = can.Bus(interface="remote", channel=server.url)
        try:
            local.send(can.Message(arbitration_id=0x123, data=b"\x01\x02", is_extended_id=False))
            received = remote.recv(RECEIVE_TIMEOUT_S)
            assert received is not None and received.arbitration_id == 0x123
            assert bytes(received.data) == b"\x01\x02"
        finally:
            remote.shutdown()
            local.shutdown()


def test_a_taken_bus_port_is_an_oserror() -> None:
    with socket.socket() as holder:
        holder.bind(("127.0.0.1", 0))
        holder.listen()
        with pytest.raises(OSError):
            LoopbackBusServer("taken", port=holder.getsockname()[1])


def _args(*argv: str) -> argparse.Namespace:
    return build_parser().parse_args(["lab", *argv])


def test_the_default_lab_configuration(tmp_path: Path) -> None:
    config = lab_cmd.lab_config(_args("--boards", "3"), "chan", tmp_path / "l.sqlite3")
    assert [(a.name, a.node_id, a.fd) for a in config.actuators] == [
        ("x", 1, True), ("y", 2, True), ("z", 3, True)
    ]
    assert {(a.bus.interface, a.bus.channel) for a in config.actuators} == {("virtual", "chan")}
    assert config.zenoh.listen == ["tcp/127.0.0.1:7447"] and not config.zenoh.multicast_scouting
    assert config.ledger.path == tmp_path / "l.sqlite3"


def test_a_daemon_configuration_runs_on_the_lab_bus(tmp_path: Path) -> None:
    toml = tmp_path / "daemon.toml"
    toml.write_text("""
[ledger]
path = "/elsewhere/ledger.sqlite3"
[zenoh]
listen = ["tcp/127.0.0.1:7500"]
[[actuators]]
name = "stage"
node_id = 4
[actuators.campaign]
trials = 3
[actuators.bus]
interface = "socketcan"
channel = "can0"
""")
    args = _args("--config", str(toml), "--classic")
    config = lab_cmd.lab_config(args, "chan", tmp_path / "lab.sqlite3")
    (axis,) = config.actuators
    assert (axis.name, axis.node_id, axis.fd, axis.campaign.trials) == ("stage", 4, False, 3)
    assert not axis.bus.fd
    (as_configured,) = lab_cmd.lab_config(_args("--config", str(toml)), "c", tmp_path).actuators
    assert as_configured.fd is True  # the TOML does not say: the lab's default, FD
    assert (axis.bus.interface, axis.bus.channel) == ("virtual", "chan")
    assert config.zenoh.listen == ["tcp/127.0.0.1:7500"]
    assert config.ledger.path == tmp_path / "lab.sqlite3"
    assert lab_cmd.try_next(config)[2].endswith("move stage --to -20e-6 --connect "
                                                "tcp/127.0.0.1:7500")


def test_a_bad_daemon_configuration_is_refused_in_words(tmp_path: Path) -> None:
    toml = tmp_path / "daemon.toml"
    toml.write_text("[[actuators]]\nname = 'x'\ncolour = 1\n")
    with pytest.raises(ConfigError, match="colour: unknown key"):
        lab_cmd.lab_config(_args("--config", str(toml)), "chan", tmp_path / "l.sqlite3")


def test_the_printed_commands_use_the_entry_point(monkeypatch: pytest.MonkeyPatch,
                                                  tmp_path: Path) -> None:
    config = lab_cmd.lab_config(_args(), "chan", tmp_path / "l.sqlite3")
    monkeypatch.setattr(shutil, "which", lambda name: "/usr/bin/piezo-ilc")
    assert lab_cmd.try_next(config) == [
        "piezo-ilc watch", "piezo-ilc status", "piezo-ilc move x --to -20e-6",
        "piezo-ilc estop x", "piezo-ilc clear-fault x",
    ]
    monkeypatch.setattr(shutil, "which", lambda name: None)
    script = tmp_path / "bin" / "piezo-ilc"
    script.parent.mkdir()
    script.write_text("#!/bin/sh\n")
    script.chmod(0o755)
    monkeypatch.setattr(sys, "argv", [str(script), "lab"])
    assert lab_cmd.try_next(config)[1] == f"{script} status"
    monkeypatch.setattr(sys, "argv", ["/somewhere/main.py", "lab"])  # python -m ...
    assert lab_cmd.try_next(config)[1] == f"{sys.executable} -m piezo_ilc.service.cli.main status"


def test_a_taken_zenoh_endpoint_is_exit_2(capsys: pytest.CaptureFixture[str]) -> None:
    with socket.socket() as holder:
        holder.bind(("127.0.0.1", 0))
        holder.listen()
        endpoint = f"tcp/127.0.0.1:{holder.getsockname()[1]}"
        args = _args("--listen", endpoint, "--bus-port", str(free_tcp_port()))
        assert lab_cmd.run(args) == 2
    assert "already in use" in capsys.readouterr().err
