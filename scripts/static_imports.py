"""Check that a static tool resolves every import: pyright (basedpyright, which bundles its
node) on service/, drivers/, sim_bus/ and tests/ with the settings of pyproject.toml
[tool.pyright], failing on any unresolved import (reportMissingImports).

Editors (pylance, pyright, jedi) resolve ``piezo_ilc.*`` through the committed folder
piezo_ilc/ of links and the editable install's plain path entry; this is the check that
they still can. Type errors pyright finds are counted and printed but do not fail: mypy
(scripts/typecheck.py) is the project's type checker.

    .venv/bin/python scripts/static_imports.py
"""

from __future__ import annotations

import collections
import json
import shutil
import subprocess
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
UNRESOLVED = "reportMissingImports"


def pyright_command() -> list[str]:
    """basedpyright of this environment (the [dev] extra installs it)."""
    beside = Path(sys.executable).with_name("basedpyright")
    found = str(beside) if beside.exists() else shutil.which("basedpyright")
    if found is None:
        raise SystemExit("static_imports: basedpyright is not installed (pip install -e '.[dev]')")
    return [found, "--outputjson"]


def main() -> int:
    version = subprocess.run([pyright_command()[0], "--version"], cwd=ROOT, check=True,
                             capture_output=True, text=True).stdout.split("\n")[0]
    run = subprocess.run(pyright_command(), cwd=ROOT, check=False, capture_output=True,
                         text=True)
    try:
        report = json.loads(run.stdout)
    except json.JSONDecodeError:
        print(run.stdout, run.stderr, sep="\n", file=sys.stderr)
        print("static_imports: pyright gave no JSON report", file=sys.stderr)
        return 1
    diagnostics = report["generalDiagnostics"]
    unresolved = [d for d in diagnostics if d.get("rule") == UNRESOLVED]
    others = collections.Counter(d.get("rule", "other") for d in diagnostics
                                 if d.get("rule") != UNRESOLVED)
    for d in unresolved:
        where = Path(d["file"]).relative_to(ROOT)
        print(f"{where}:{d['range']['start']['line'] + 1}: {d['message']}")
    print(f"{version}: {report['summary']['filesAnalyzed']} files, "
          f"{len(unresolved)} unresolved imports ({UNRESOLVED}); "
          f"other findings, not gated (mypy is the type check): {sum(others.values())}")
    return 1 if unresolved else 0


if __name__ == "__main__":
    sys.exit(main())
