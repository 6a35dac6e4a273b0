"""Run mypy (strict, settings in pyproject.toml [tool.mypy]) on the package piezo_ilc.

mypy reads the code through the committed folder piezo_ilc/ (relative links to service/,
drivers/ and sim_bus/), the same names the code is imported by; no link tree is built.
Kept so that the documented command stays one line; plain ``.venv/bin/mypy`` is the same.
Extra arguments go to mypy.

    .venv/bin/python scripts/typecheck.py
"""

from __future__ import annotations

import subprocess
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]


def main() -> int:
    command = [sys.executable, "-m", "mypy", *sys.argv[1:]]
    return subprocess.run(command, cwd=ROOT, check=False).returncode


if __name__ == "__main__":
    sys.exit(main())
