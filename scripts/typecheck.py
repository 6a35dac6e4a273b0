"""Run mypy (strict, settings in pyproject.toml) on the installed layout piezo_ilc.*.

The repository keeps service/, drivers/ and sim_bus/ at the top while the code imports
them as piezo_ilc.service, piezo_ilc.drivers and piezo_ilc.sim_bus. The editable install
maps the names with an import hook, which mypy cannot follow, so this script links the
three folders into build/typecheck/piezo_ilc/ and runs mypy there. Extra arguments go to
mypy.

    .venv/bin/python scripts/typecheck.py
"""

from __future__ import annotations

import os
import subprocess
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
PACKAGES = ("service", "drivers", "sim_bus")


def link_tree() -> Path:
    """build/typecheck/piezo_ilc/<package> -> ../../../<package>, made idempotently."""
    namespace = ROOT / "build" / "typecheck" / "piezo_ilc"
    namespace.mkdir(parents=True, exist_ok=True)
    for name in PACKAGES:
        link = namespace / name
        target = Path(os.path.relpath(ROOT / name, namespace))
        if link.is_symlink() and Path(os.readlink(link)) == target:
            continue
        if link.is_symlink() or link.exists():
            link.unlink()
        link.symlink_to(target, target_is_directory=True)
    return namespace


def main() -> int:
    link_tree()
    command = [sys.executable, "-m", "mypy", *sys.argv[1:]]
    return subprocess.run(command, cwd=ROOT, check=False).returncode


if __name__ == "__main__":
    sys.exit(main())
