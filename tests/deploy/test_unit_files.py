"""The systemd unit, the systemd-networkd files and can-setup.sh, read as systemd would."""

from __future__ import annotations

import gzip
import re
import shutil
import subprocess
import tomllib
from pathlib import Path, PurePosixPath

import pytest

from tests.deploy.sandbox import service_settings

REPO = Path(__file__).resolve().parents[2]
DEPLOY = REPO / "deploy"
UNIT = DEPLOY / "piezo-ilc.service"
NETWORKD = DEPLOY / "systemd-networkd"
MAN5 = Path("/usr/share/man/man5")
MAX_EXPOSURE = 1.5  # `systemd-analyze security` was 6.7 MEDIUM before the hardening


def unit_file(path: Path) -> dict[str, dict[str, list[str]]]:
    """section -> key -> values (repeated keys kept in order), comments dropped."""
    sections: dict[str, dict[str, list[str]]] = {}
    current: dict[str, list[str]] | None = None
    for raw in path.read_text(encoding="utf-8").splitlines():
        line = raw.strip()
        if not line or line.startswith(("#", ";")):
            continue
        if line.startswith("[") and line.endswith("]"):
            current = sections.setdefault(line[1:-1], {})
            continue
        assert current is not None and "=" in line, f"{path.name}: stray line {line!r}"
        key, value = line.split("=", 1)
        current.setdefault(key.strip(), []).append(value.strip())
    return sections


def one(values: dict[str, list[str]], key: str) -> str:
    assert len(values.get(key, [])) == 1, f"{key}= should appear once: {values.get(key)}"
    return values[key][0]


def test_readiness_notification_and_restart_policy() -> None:
    service = unit_file(UNIT)["Service"]
    assert one(service, "Type") == "notify" and one(service, "NotifyAccess") == "main"
    assert one(service, "Restart") == "on-failure"
    assert one(service, "RestartPreventExitStatus") == "2"  # bad configuration: no loop
    assert one(service, "ExecStart") == (
        "/opt/piezo-ilc/.venv/bin/piezo-ilc daemon --config /etc/piezo-ilc/piezo-ilc.toml")


def test_can0_ordering_binds_to_the_device() -> None:
    unit = unit_file(UNIT)
    device = "sys-subsystem-net-devices-can0.device"
    assert one(unit["Unit"], "BindsTo") == device
    assert device in one(unit["Unit"], "After").split()
    assert device in one(unit["Install"], "WantedBy").split()


def test_the_example_configuration_writes_only_where_the_unit_lets_it() -> None:
    service = unit_file(UNIT)["Service"]
    assert one(service, "ProtectSystem") == "strict"
    writable = [PurePosixPath("/var/lib") / one(service, "StateDirectory"),
                PurePosixPath("/var/log") / one(service, "LogsDirectory")]
    text = (DEPLOY / "piezo-ilc.example.toml").read_text(encoding="utf-8")
    ledger = PurePosixPath(tomllib.loads(text)["ledger"]["path"])
    # The recording path is commented out in the example (no recording by default).
    (recording,) = re.findall(r'^# log_path = "([^"]+)"', text, flags=re.MULTILINE)
    for path in (ledger, PurePosixPath(recording)):
        assert any(path.is_relative_to(place) for place in writable), path
    assert PurePosixPath(recording).parent == writable[1]


@pytest.mark.parametrize(
    ("key", "value"),
    [
        ("NoNewPrivileges", "yes"), ("CapabilityBoundingSet", ""), ("AmbientCapabilities", ""),
        ("ProtectHome", "yes"), ("PrivateTmp", "yes"), ("PrivateDevices", "yes"),
        ("ProtectKernelTunables", "yes"), ("ProtectKernelModules", "yes"),
        ("ProtectKernelLogs", "yes"), ("ProtectControlGroups", "yes"), ("ProtectClock", "yes"),
        ("RestrictNamespaces", "yes"), ("LockPersonality", "yes"),
        ("MemoryDenyWriteExecute", "yes"), ("SystemCallArchitectures", "native"),
        ("SystemCallErrorNumber", "EPERM"), ("IPAddressDeny", "any"),
        ("IPAddressAllow", "localhost"), ("UMask", "0027"), ("ProcSubset", "pid"),
    ],
)
def test_hardening(key: str, value: str) -> None:
    assert one(unit_file(UNIT)["Service"], key) == value


def test_sockets_the_daemon_needs_and_no_private_network() -> None:
    service = unit_file(UNIT)["Service"]
    assert set(one(service, "RestrictAddressFamilies").split()) == {
        "AF_UNIX", "AF_INET", "AF_INET6", "AF_NETLINK", "AF_CAN"}
    assert "PrivateNetwork" not in service  # SocketCAN lives in the host's netns
    assert service["SystemCallFilter"] == ["@system-service", "~@privileged @resources"]
    # The lab-subnet line of a routed layout, commented out.
    assert re.search(r"^#IPAddressAllow=\S+/\d+$", UNIT.read_text(), flags=re.MULTILINE)


def test_the_sandbox_helper_reads_the_unit_like_this_test() -> None:
    assert service_settings(UNIT) == unit_file(UNIT)["Service"]


@pytest.mark.skipif(shutil.which("systemd-analyze") is None, reason="no systemd-analyze")
def test_systemd_analyze_verify_and_security() -> None:
    verify = subprocess.run(["systemd-analyze", "verify", str(UNIT)], capture_output=True,
                            text=True, timeout=60)
    # The only complaint allowed on a development machine: the install path is absent.
    problems = [line for line in verify.stderr.splitlines()
                if line.strip() and "is not executable" not in line]
    assert problems == []
    security = subprocess.run(
        ["systemd-analyze", "security", "--offline=yes", "--no-pager", str(UNIT)],
        capture_output=True, text=True, timeout=60)
    match = re.search(r"Overall exposure level for \S+: (\d+\.\d+) (\w+)", security.stdout)
    assert match is not None, security.stdout + security.stderr
    print(f"systemd-analyze security --offline=yes: {match[1]} {match[2]}")
    assert float(match[1]) <= MAX_EXPOSURE


def _networkd(name: str) -> dict[str, dict[str, list[str]]]:
    return unit_file(NETWORKD / name)


def test_can0_network_sets_fd_bit_rates() -> None:
    network = _networkd("80-can0.network")
    assert one(network["Match"], "Name") == "can0"
    can = network["CAN"]
    assert one(can, "BitRate") == "1M" and one(can, "DataBitRate") == "5M"
    assert one(can, "FDMode") == "yes" and one(can, "RestartSec") == "100ms"
    assert one(network["Link"], "RequiredForOnline") == "carrier"
    link = _networkd("80-can0.link")
    assert one(link["Match"], "OriginalName") == "can0"
    assert one(link["Link"], "TransmitQueueLength") == "1000"


def test_vcan_netdev_is_fd_capable() -> None:
    netdev = _networkd("80-vcan0.netdev")["NetDev"]
    assert one(netdev, "Name") == "vcan0" and one(netdev, "Kind") == "vcan"
    assert one(netdev, "MTUBytes") == "72"
    assert one(_networkd("80-vcan0.network")["Match"], "Name") == "vcan0"


@pytest.mark.parametrize(
    ("files", "manual"),
    [(("80-can0.network", "80-vcan0.network"), "systemd.network.5.gz"),
     (("80-vcan0.netdev",), "systemd.netdev.5.gz")],
)
def test_networkd_keys_are_documented_keys(files: tuple[str, ...], manual: str) -> None:
    page = MAN5 / manual
    if not page.exists():
        pytest.skip(f"no {page} to check the keys against")
    text = gzip.decompress(page.read_bytes()).decode("utf-8", errors="replace")
    for name in files:
        for section, values in _networkd(name).items():
            assert f"[{section}]" in text.replace("\\&", ""), (name, section)
            for key in values:
                assert f"{key}=" in text, (name, key)


def test_can_setup_down_needs_an_interface() -> None:
    script = DEPLOY / "can-setup.sh"
    assert subprocess.run(["bash", "-n", str(script)], timeout=30).returncode == 0
    down = subprocess.run(["bash", str(script), "down"], capture_output=True, text=True,
                          timeout=30)
    assert down.returncode == 2
    assert "can-setup.sh down IFACE" in down.stdout and "set -euo" not in down.stdout
