"""The distribution installs one import name, ``piezo_ilc``, from the folders the repository
keeps at the top (service/, drivers/, sim_bus/), reached through the committed folder
piezo_ilc/ of relative links; the editable install is a plain path entry that static tools
(pyright, jedi, mypy) read, not an import hook."""

from __future__ import annotations

import os
import subprocess
import sys
import sysconfig
import tomllib
import zipfile
from pathlib import Path

import pytest

from tests.wheel import build_wheel

ROOT = Path(__file__).resolve().parents[1]
FOLDERS = {"service": "piezo_ilc.service", "drivers": "piezo_ilc.drivers",
           "sim_bus": "piezo_ilc.sim_bus"}


def pyproject() -> dict[str, object]:
    return tomllib.loads((ROOT / "pyproject.toml").read_text(encoding="utf-8"))


def test_the_package_list_names_every_package_folder() -> None:
    setuptools = pyproject()["tool"]["setuptools"]  # type: ignore[index]
    # One root for every package: setuptools' editable install is then a static .pth
    assert setuptools["package-dir"] == {"": "."}
    namespace = ROOT / "piezo_ilc"
    assert not (namespace / "__init__.py").exists(), "piezo_ilc is a namespace package"
    for folder in FOLDERS:
        link = namespace / folder
        assert link.is_symlink(), f"piezo_ilc/{folder} must be a link to ../{folder}"
        assert os.readlink(link) == f"../{folder}"
    assert sorted(p.name for p in namespace.iterdir()) == sorted(FOLDERS)
    on_disk = {
        ".".join((FOLDERS[init.relative_to(ROOT).parts[0]], *init.relative_to(ROOT).parts[1:-1]))
        for folder in FOLDERS
        for init in (ROOT / folder).rglob("__init__.py")
    }
    assert set(setuptools["packages"]) == on_disk | {"piezo_ilc"}


def test_an_editable_install_is_a_path_entry_static_tools_read() -> None:
    """pip install -e . writes a .pth with the repository root (no finder module)."""
    site = Path(sysconfig.get_paths()["purelib"])
    pth = sorted(site.glob("__editable__.piezo_ilc-*.pth"))
    if not pth:
        pytest.skip(f"piezo_ilc is not installed in editable mode in {site}")
    (entry,) = pth
    assert entry.read_text().strip() == str(ROOT)
    assert not list(site.glob("__editable___piezo_ilc_*_finder.py"))
    import piezo_ilc.service

    assert Path(piezo_ilc.service.__file__ or "").resolve() == ROOT / "service" / "__init__.py"


@pytest.mark.timeout(600)
def test_the_wheel_has_one_top_level_name_and_runs_from_anywhere(tmp_path: Path) -> None:
    wheel = build_wheel(tmp_path)
    with zipfile.ZipFile(wheel) as archive:
        names = archive.namelist()
    top = {n.split("/")[0] for n in names if not n.split("/")[0].endswith(".dist-info")}
    assert top == {"piezo_ilc"}
    assert "piezo_ilc/drivers/protocol/piezo_board.dbc" in names
    assert "piezo_ilc/sim_bus/plant/actuators/default.toml" in names
    assert "piezo_ilc/service/py.typed" in names

    # A fresh venv: the wheel installed into it, its dependencies seen through a path
    # entry to this environment's site-packages (no network here, no editable hook).
    venv = tmp_path / "fresh"
    subprocess.run([sys.executable, "-m", "venv", str(venv)], check=True)
    python = venv / "bin" / "python"
    subprocess.run([str(python), "-m", "pip", "install", "-q", "--no-deps", "--no-index",
                    str(wheel)], check=True)
    fresh_site = subprocess.run(
        [str(python), "-c", "import sysconfig; print(sysconfig.get_paths()['purelib'])"],
        check=True, capture_output=True, text=True).stdout.strip()
    Path(fresh_site, "deps-from-dev-venv.pth").write_text(sysconfig.get_paths()["purelib"] + "\n")

    elsewhere = tmp_path / "elsewhere"
    elsewhere.mkdir()
    env = {k: v for k, v in os.environ.items() if k != "PYTHONPATH"}
    run = subprocess.run([str(venv / "bin" / "piezo-ilc"), "tables", "-o", "lut.csv"],
                         cwd=elsewhere, env=env, capture_output=True, text=True, timeout=300)
    assert run.returncode == 0, run.stderr
    header = (elsewhere / "lut.csv").read_text().splitlines()[0]
    assert header == "alpha_rad,c1_V,c2_V,s1_V,s2_V,contact1,contact2"
    where = subprocess.run(
        [str(python), "-c", "import piezo_ilc.service as s; print(s.__file__)"],
        cwd=elsewhere, env=env, check=True, capture_output=True, text=True).stdout
    assert where.startswith(fresh_site), where
    bare = subprocess.run([str(python), "-c", "import service"], cwd=elsewhere, env=env,
                          capture_output=True, text=True)
    assert bare.returncode != 0, "the wheel must not install a top-level 'service'"
