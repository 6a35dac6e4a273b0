"""The install recipe: the wheel, deploy/install.sh into a temporary root, the installed CLI.

The wheel is built offline (`pip wheel --no-deps --no-build-isolation`, as an admin
without network access would with the build tools at hand) and installed by the script
with `--pip-args "--no-deps --no-index"`; the test then points the new venv at this
environment's site-packages for the dependencies (no network here) and runs the
installed `piezo-ilc`.
"""

from __future__ import annotations

import os
import stat
import subprocess
import sys
import sysconfig
import zipfile
from collections.abc import Iterator
from pathlib import Path

import pytest

from tests.deploy.notify import NotifiedProcess
from tests.wheel import build_wheel

REPO = Path(__file__).resolve().parents[2]
INSTALL = REPO / "deploy" / "install.sh"
PACKAGE_FOLDERS = {"service": "piezo_ilc/service", "drivers": "piezo_ilc/drivers",
                   "sim_bus": "piezo_ilc/sim_bus"}
PREFIX = "/opt/piezo-ilc"


@pytest.fixture(scope="module")
def wheel(tmp_path_factory: pytest.TempPathFactory) -> Path:
    return build_wheel(tmp_path_factory.mktemp("wheel"))


def install(root: Path, wheel: Path, *extra: str) -> subprocess.CompletedProcess[str]:
    return subprocess.run(
        ["bash", str(INSTALL), "--root", str(root), "--wheel", str(wheel), "--python",
         sys.executable, "--pip-args", "--no-deps --no-index", "--no-check", *extra],
        capture_output=True, text=True, timeout=300, check=False,
    )


@pytest.fixture(scope="module")
def installed(wheel: Path, tmp_path_factory: pytest.TempPathFactory) -> Iterator[Path]:
    root = tmp_path_factory.mktemp("root")
    result = install(root, wheel, "--vcan")
    assert result.returncode == 0, result.stdout + result.stderr
    venv = root / PREFIX.lstrip("/") / ".venv"
    purelib = subprocess.run(
        [str(venv / "bin" / "python"), "-c", "import sysconfig; print(sysconfig.get_paths()"
         "['purelib'])"], check=True, capture_output=True, text=True).stdout.strip()
    Path(purelib, "deps-from-dev-venv.pth").write_text(sysconfig.get_paths()["purelib"] + "\n")
    yield root


def run_installed(root: Path, *args: str, timeout: float = 120) -> subprocess.CompletedProcess[str]:
    env = {k: v for k, v in os.environ.items() if k not in ("PYTHONPATH", "NOTIFY_SOCKET")}
    return subprocess.run([str(root / PREFIX.lstrip("/") / ".venv/bin/piezo-ilc"), *args],
                          capture_output=True, text=True, timeout=timeout, cwd=root, env=env,
                          check=False)


def test_the_wheel_carries_every_runtime_file(wheel: Path) -> None:
    with zipfile.ZipFile(wheel) as archive:
        names = set(archive.namelist())
    data = [
        f"{PACKAGE_FOLDERS[path.relative_to(REPO).parts[0]]}/"
        + "/".join(path.relative_to(REPO).parts[1:])
        for folder in PACKAGE_FOLDERS
        for path in (REPO / folder).rglob("*")
        if path.is_file() and path.suffix not in (".py", ".pyc") and "__pycache__" not in path.parts
    ]
    assert "piezo_ilc/drivers/protocol/piezo_board.dbc" in data  # the scan sees the files
    assert "piezo_ilc/sim_bus/plant/actuators/default.toml" in data
    assert sorted(set(data) - names) == []
    assert any(n.endswith(".dist-info/licenses/LICENSE") for n in names)


def test_the_installed_command_reports_its_version(installed: Path) -> None:
    result = run_installed(installed, "--version")
    assert result.returncode == 0, result.stderr
    assert result.stdout == "piezo-ilc 0.1.0\n"
    # The installed package, not the source tree: the wheel's copy answers.
    where = subprocess.run(
        [str(installed / PREFIX.lstrip("/") / ".venv/bin/python"), "-c",
         "import piezo_ilc.drivers.protocol.codec as c; print(c.__file__)"],
        capture_output=True, text=True, check=True, cwd=installed).stdout
    assert where.startswith(str(installed)), where


def test_the_installed_configuration_checks(installed: Path) -> None:
    config = installed / "etc/piezo-ilc/piezo-ilc.toml"
    assert stat.S_IMODE(config.stat().st_mode) == 0o640
    assert stat.S_IMODE(config.parent.stat().st_mode) == 0o750
    result = run_installed(installed, "daemon", "--config", str(config), "--check")
    assert result.returncode == 0, result.stderr
    assert "x: node 1 on socketcan:can0" in result.stdout


def test_the_installed_files(installed: Path) -> None:
    unit = (installed / "etc/systemd/system/piezo-ilc.service").read_text()
    assert f"ExecStart={PREFIX}/.venv/bin/piezo-ilc daemon --config" in unit
    sysusers = (installed / "etc/sysusers.d/piezo-ilc.conf").read_text()
    assert any(line.split()[:2] == ["u", "piezo-ilc"] for line in sysusers.splitlines())
    for name in ("80-can0.network", "80-can0.link", "80-vcan0.netdev", "80-vcan0.network"):
        assert (installed / "etc/systemd/network" / name).read_bytes() == (
            REPO / "deploy/systemd-networkd" / name).read_bytes()
    for doc in ("deploy.md", "operator.md"):
        assert (installed / PREFIX.lstrip("/") / "docs" / doc).is_file()
    assert (installed / PREFIX.lstrip("/") / "LICENSE").read_text().startswith("MIT License")


@pytest.mark.timeout(240)
def test_the_installed_daemon_and_simulator_run(installed: Path, tmp_path: Path) -> None:
    # The wheel's DBC and actuator files at work: a simulated board from the installed copy.
    sim = run_installed(installed, "sim", "--interface", "virtual", "--channel", "inst",
                        "--duration", "0.3")
    assert sim.returncode == 0, sim.stderr
    assert sim.stdout.startswith("sim board ready: node 1 on virtual:inst")
    config = tmp_path / "virtual.toml"
    config.write_text(
        f'zenoh_enabled = false\n[ledger]\npath = "{tmp_path / "ledger.sqlite3"}"\n'
        '[[actuators]]\nname = "x"\n[actuators.bus]\ninterface = "virtual"\n'
        'channel = "installed"\n', encoding="utf-8")
    assert run_installed(installed, "daemon", "--config", str(config), "--check").returncode == 0
    env = {k: v for k, v in os.environ.items() if k not in ("PYTHONPATH", "JOURNAL_STREAM")}
    command = [str(installed / PREFIX.lstrip("/") / ".venv/bin/piezo-ilc"), "daemon",
               "--config", str(config)]
    with NotifiedProcess(command, tmp_path / "notify", cwd=tmp_path, env=env,
                         ready_timeout_s=120.0) as run:
        assert run.ready["READY"] == "1"
        run.stop()
    err = run.stderr
    assert run.returncode == 0, err
    assert "daemon ready" in err


@pytest.mark.slow  # two more venvs: about 8 s
def test_a_second_install_keeps_the_administrators_edits(wheel: Path, tmp_path: Path) -> None:
    root = tmp_path / "root"
    assert install(root, wheel).returncode == 0
    config = root / "etc/piezo-ilc/piezo-ilc.toml"
    config.write_text(config.read_text() + "\n# edited by the admin\n")
    again = install(root, wheel)
    assert again.returncode == 0, again.stderr
    assert config.read_text().endswith("# edited by the admin\n")
    assert (config.parent / "piezo-ilc.toml.new").read_bytes() == (
        REPO / "deploy/piezo-ilc.example.toml").read_bytes()
    assert "kept /etc/piezo-ilc/piezo-ilc.toml" in again.stdout


@pytest.mark.slow  # one more venv: about 7 s
def test_another_prefix_is_written_into_the_unit(wheel: Path, tmp_path: Path) -> None:
    result = install(tmp_path / "root", wheel, "--prefix", "/srv/piezo")
    assert result.returncode == 0, result.stderr
    unit = (tmp_path / "root/etc/systemd/system/piezo-ilc.service").read_text()
    assert "ExecStart=/srv/piezo/.venv/bin/piezo-ilc daemon" in unit
    assert "/opt/piezo-ilc" not in unit
    assert (tmp_path / "root/srv/piezo/.venv/bin/piezo-ilc").exists()


@pytest.mark.parametrize(
    "args", [["--bogus"], ["--wheel"], ["--prefix", "relative/path", "--wheel", "x.whl"]])
def test_usage_errors(args: list[str], tmp_path: Path) -> None:
    result = subprocess.run(["bash", str(INSTALL), "--root", str(tmp_path), *args],
                            capture_output=True, text=True, timeout=60, check=False)
    assert result.returncode in (1, 2), result
    assert result.returncode == 2 or "--prefix must be an absolute path" in result.stderr
    assert "Traceback" not in result.stderr and not (tmp_path / "opt").exists()


def test_a_missing_wheel_is_named(tmp_path: Path) -> None:
    result = subprocess.run(
        ["bash", str(INSTALL), "--root", str(tmp_path), "--wheel", str(tmp_path / "no.whl")],
        capture_output=True, text=True, timeout=60, check=False)
    assert result.returncode == 1 and f"no such wheel: {tmp_path / 'no.whl'}" in result.stderr
