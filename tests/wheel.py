"""Building the distribution's wheel in a test: offline (the tests run in a network
namespace; the dev extras carry setuptools) and from a copy of the tree (an in-tree
build leaves build/lib behind, whose stale modules a later build would package)."""

from __future__ import annotations

import shutil
import subprocess
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
NOT_SOURCES = (".git", ".venv", "build", "dist", "*.egg-info", "__pycache__", ".*_cache",
               "runs", "out")


def build_wheel(work: Path) -> Path:
    """The wheel of this checkout, built under ``work``."""
    source = work / "source"
    shutil.copytree(ROOT, source, ignore=shutil.ignore_patterns(*NOT_SOURCES))
    dist = work / "dist"
    subprocess.run(
        [sys.executable, "-m", "pip", "wheel", "-q", "--no-deps", "--no-build-isolation",
         "-w", str(dist), str(source)],
        check=True, cwd=work, timeout=300,
    )
    (wheel,) = dist.glob("piezo_ilc-*.whl")
    return wheel
