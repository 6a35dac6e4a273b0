"""Every shell command in README.md and docs/*.md is run here, or listed with the reason it
cannot run here and the test that covers it instead: the docs cannot drift silently.

The commands are the lines of the fenced ``bash``, ``console``, ``sh`` and ``shell`` blocks
(comments dropped, backslash continuations joined, a ``for … done`` loop one command).
``PLANS`` holds one entry per command: ``Run`` (run with bash in a temporary directory
whose ``.venv`` links to this test's venv, with a time limit, loopback only; the figures
are printed) or ``NotHere`` (why, and where it is covered). A command missing from
``PLANS``, or a plan whose command left the docs, fails the first test.
"""

from __future__ import annotations

import os
import re
import shutil
import subprocess
import sys
import time
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import pytest

ROOT = Path(__file__).resolve().parents[2]
DOCUMENTS = (ROOT / "README.md", *sorted((ROOT / "docs").glob("*.md")))
SHELL_FENCES = ("bash", "console", "sh", "shell")
FENCE = re.compile(r"^```(\w*)[^\n]*\n(.*?)^```", re.MULTILINE | re.DOTALL)
VENV = Path(sys.executable).parent.parent
COMMAND_TIMEOUT_S = 120.0  # the slowest command run by default (an experiment) takes ~10 s


def shell_commands(text: str) -> list[str]:
    """The commands of the shell blocks of one Markdown text, in order."""
    commands: list[str] = []
    for match in FENCE.finditer(text):
        if match.group(1) not in SHELL_FENCES:
            continue
        pending = ""
        loop: list[str] = []
        for raw in match.group(2).splitlines():
            line = raw.rstrip()
            if pending:
                line = pending + " " + line.strip()
                pending = ""
            if line.endswith("\\"):
                pending = line[:-1].rstrip()
                continue
            stripped = line.strip()
            if not stripped or stripped.startswith("#"):
                continue
            stripped = stripped.removeprefix("$ ")
            if loop or re.match(r"^(for|while) ", stripped):
                loop.append(stripped)
                if stripped == "done":
                    commands.append("\n".join(loop))
                    loop = []
                continue
            commands.append(stripped)
    return commands


def documented() -> dict[str, list[str]]:
    """command -> the documents that show it."""
    found: dict[str, list[str]] = {}
    for path in DOCUMENTS:
        for command in shell_commands(path.read_text(encoding="utf-8")):
            found.setdefault(command, []).append(str(path.relative_to(ROOT)))
    return found


@dataclass(frozen=True)
class Run:
    """Run the command as written; ``setup`` prepares the files it reads, ``check`` its
    result (exit 0 is always required)."""

    setup: Callable[[Path], None] | None = None
    check: Callable[[Path, subprocess.CompletedProcess[str]], None] | None = None
    slow: bool = False
    timeout_s: float = COMMAND_TIMEOUT_S


@dataclass(frozen=True)
class NotHere:
    """Not run by this test: why, and what runs it (or its parts) instead."""

    reason: str
    covered_by: str


def _short_campaign_ledger(directory: Path) -> None:
    """ledger.sqlite3 of a 2-trial campaign on the simulated board (the daemon's own),
    made once per test session and copied."""
    import asyncio

    from tests.daemon.test_export_trial import _short_campaign

    made = directory.parent / "doc-commands-campaign" / "ledger.sqlite3"
    if not made.exists():
        made.parent.mkdir(exist_ok=True)
        shutil.copy(asyncio.run(_short_campaign(made.parent / "run")), made)
    shutil.copy(made, directory / "ledger.sqlite3")


def _has_npz(name: str) -> Callable[[Path, subprocess.CompletedProcess[str]], None]:
    def check(directory: Path, run: subprocess.CompletedProcess[str]) -> None:
        with np.load(directory / name) as data:
            assert {"t", "alpha", "position"} <= set(data.files)

    return check


def _csv_header(directory: Path, run: subprocess.CompletedProcess[str]) -> None:
    header = (directory / "lut.csv").read_text().splitlines()[0]
    assert header == "alpha_rad,c1_V,c2_V,s1_V,s2_V,contact1,contact2"


def _learned_tables(directory: Path, run: subprocess.CompletedProcess[str]) -> None:
    _csv_header(directory, run)
    assert "(the state's only knot)" in run.stdout, run.stdout


def _certificate_has_the_name(directory: Path, run: subprocess.CompletedProcess[str]) -> None:
    text = subprocess.run(["openssl", "x509", "-in", str(directory / "router-cert.pem"),
                           "-noout", "-text"], capture_output=True, text=True, check=True,
                          timeout=30).stdout
    assert "DNS:router.lab.example" in text


def _learned(directory: Path, run: subprocess.CompletedProcess[str]) -> None:
    assert (directory / "state.json").is_file() and "Hz" in run.stdout, run.stdout


def _after(first: Callable[[Path], None] | None, *steps: str) -> Callable[[Path], None]:
    """Prepare as ``first``, then run the earlier commands of the same walk-through (they
    make the files this one reads)."""

    def setup(directory: Path) -> None:
        if first is not None:
            first(directory)
        for step in steps:
            plan = PLANS[step]
            assert isinstance(plan, Run)
            _run(step, directory, plan)

    return setup


_INSTALL = "python3 -m venv .venv && .venv/bin/pip install -q -e '.[dev]'"
_OPENSSL_CA = ("openssl req -x509 -newkey rsa:3072 -nodes -days 3650 -subj /CN=lab-ca "
               "-keyout ca-key.pem -out ca.pem")
_OPENSSL_CSR = ("openssl req -newkey rsa:3072 -nodes -subj /CN=router.lab.example "
                "-keyout router-key.pem -out router.csr")
_OPENSSL_SIGN = ("openssl x509 -req -in router.csr -CA ca.pem -CAkey ca-key.pem "
                 "-CAcreateserial -days 825 -extfile <(echo "
                 "subjectAltName=DNS:router.lab.example) -out router-cert.pem")
_TABLES = ".venv/bin/piezo-ilc tables -o lut.csv"
_EXPORT = ".venv/bin/piezo-ilc export-trial ledger.sqlite3 --trial 2 -o trial.npz"
_LEARN = ".venv/bin/piezo-ilc learn trial.npz --state state.json"
_LEARNED_TABLES = ".venv/bin/piezo-ilc tables --state state.json -o lut.csv"
_VCAN_VM = "the vcan suite in .ci/run (a VM with a real vcan0: tests/bus, tests/deploy -m vcan)"

_LAB_WHY = "a server that stays up until Ctrl-C, and commands against it (in another terminal)"
_LAB_TEST = ("tests/operator/test_lab_cmd.py::test_lab_then_the_documented_commands (slow) "
             "starts the lab and runs these as subprocesses")
_TWO_PROCESS_TEST = ("tests/operator/test_lab_cmd.py::test_sim_and_daemon_as_two_processes_on_"
                     "a_loopback_bus (slow)")

PLANS: dict[str, Run | NotHere] = {
    f"{_INSTALL} && .venv/bin/piezo-ilc demo": NotHere(
        "a fresh venv and install need the network and minutes; then the full demo (~1 min)",
        ".ci/run installs exactly so; tests/operator/test_demo.py::"
        "test_full_demo_from_the_command_line (slow) runs the demo as the README does"),
    f"{_INSTALL} && .venv/bin/python -m pytest": NotHere(
        "the test suite itself (minutes; it would run this test inside itself)",
        ".ci/run runs the install and the default suite"),
    _TABLES: Run(check=_csv_header),
    _EXPORT: Run(setup=_short_campaign_ledger, check=_has_npz("trial.npz")),
    _LEARN: Run(setup=_after(_short_campaign_ledger, _EXPORT), check=_learned),
    _LEARNED_TABLES: Run(setup=_after(_short_campaign_ledger, _EXPORT, _LEARN),
                         check=_learned_tables),
    ".venv/bin/piezo-ilc experiment fig10     # Fig. 10/11 analogue": NotHere(
        "a full experiment campaign: minutes",
        "tests/experiments/test_experiments.py::test_each_experiment_writes_its_csv_and_png"
        "[fig10] (slow) and test_short_fig10_campaign_keeps_the_fig11_trials"),
    ".venv/bin/piezo-ilc experiment compare   # five methods side by side": NotHere(
        "five methods on two actuators: minutes",
        "tests/experiments/test_experiments.py::test_full_comparison_conclusions_hold_for_"
        "two_seeds (slow) and test_short_comparison_supports_its_conclusions"),
    ".venv/bin/piezo-ilc experiment list                 # what there is": Run(),
    ".venv/bin/piezo-ilc experiment compare              # one experiment, seed 0": NotHere(
        "the same comparison as above: minutes",
        "tests/experiments/test_experiments.py::test_full_comparison_conclusions_hold_for_"
        "two_seeds (slow)"),
    ".venv/bin/piezo-ilc experiment fig10 --seed 1 --out /tmp/fig10 --actuator "
    "stiff-hysteretic": NotHere(
        "a full fig10 campaign (minutes) writing to /tmp/fig10 outside the test's folder",
        "tests/experiments/test_experiments.py::test_each_experiment_writes_its_csv_and_png"
        "[fig10] (slow; seed 1, its own folder)"),
    "for n in fig7 fig10 fig12 fig13 rate robustness compare; do\n"
    ".venv/bin/piezo-ilc experiment $n && cp runs/experiments/$n/$n.png "
    "docs/img/experiment-$n.png\ndone": NotHere(
        "regenerates the committed figures (all experiments: tens of minutes)",
        "each experiment: tests/experiments/test_experiments.py (fig7 by default, the rest "
        "slow)"),
    "piezo-ilc tables [--state S.json] --f-alpha F -o lut.csv [--config FILE [--actuator "
    "NAME]]": NotHere(
        "a synopsis ([...] are optional parts, F a placeholder)",
        "its concrete forms: the README's offline loop above (run here) and "
        "tests/learning/test_cli.py"),
    "piezo-ilc learn trial.csv --state S.json [--config FILE [--actuator NAME]]": NotHere(
        "a synopsis", "the README's offline loop above (run here) and tests/learning/test_cli.py"),
    "piezo-ilc export-trial LEDGER --trial N [--campaign ID] [--config DAEMON.toml] -o "
    "trial.npz": NotHere(
        "a synopsis", "the README's offline loop above (run here) and "
        "tests/daemon/test_export_trial.py"),
    ".venv/bin/python benchmarks/bench_learning.py          # N = 1e4, 1e5, 1e6 (1–3 min)":
        NotHere("a benchmark of minutes (N = 1e6 against dense lstsq)",
                "the --quick line below, run here (slow)"),
    ".venv/bin/python benchmarks/bench_learning.py --quick  # N = 1e4, 1e5": Run(
        slow=True, timeout_s=600.0),
    "python3 -m pip wheel --no-deps -w dist .            # the wheel: "
    "dist/piezo_ilc-0.1.0-py3-none-any.whl": NotHere(
        "builds in the source tree (build/, dist/ left behind) and fetches the build "
        "backend from the network (build isolation)",
        "tests/test_packaging.py::test_the_wheel_has_one_top_level_name_and_runs_from_anywhere"
        " (the same pip wheel, offline, from a copy)"),
    "deploy/install.sh --wheel dist/piezo_ilc-0.1.0-py3-none-any.whl": NotHere(
        "installs into / as root (systemd-sysusers, /etc, /opt)",
        "tests/deploy/test_install.py (install.sh --root into a staging root)"),
    "$EDITOR /etc/piezo-ilc/piezo-ilc.toml               # actuators, bus, ledger (see below)":
        NotHere("an interactive edit of the installed file",
                "tests/deploy/test_example_config.py (the example it starts from)"),
    "$EDITOR /etc/systemd/network/80-can0.network        # the board's bit rates": NotHere(
        "an interactive edit of the installed file",
        "tests/deploy/test_unit_files.py (the systemd-networkd files)"),
    "/opt/piezo-ilc/.venv/bin/piezo-ilc daemon --config /etc/piezo-ilc/piezo-ilc.toml "
    "--check": NotHere(
        "the installed daemon under /opt (a deployment)",
        "tests/deploy/test_install.py::test_the_installed_configuration_checks"),
    "systemctl enable --now systemd-networkd piezo-ilc": NotHere(
        "systemd on a lab PC (enables services at boot)",
        "tests/deploy/test_unit_files.py and tests/operator/test_deploy.py::"
        "test_systemd_accepts_the_unit (systemd-analyze verify)"),
    _OPENSSL_CA: Run(),
    _OPENSSL_CSR: Run(),
    _OPENSSL_SIGN: Run(setup=_after(None, _OPENSSL_CA, _OPENSSL_CSR),
                       check=_certificate_has_the_name),
    "deploy/can-setup.sh classic can0 1000000          # CAN 2.0 at 1 Mbit/s": NotHere(
        "root and a CAN interface can0", "tests/operator/test_deploy.py::"
        "test_can_setup_covers_classic_fd_and_vcan (the commands it issues)"),
    "deploy/can-setup.sh fd can0 1000000 5000000       # CAN FD, 1 Mbit/s nominal, 5 Mbit/s "
    "data": NotHere("root and a CAN FD interface can0", "tests/operator/test_deploy.py::"
                    "test_can_setup_covers_classic_fd_and_vcan"),
    "deploy/can-setup.sh vcan vcan0                    # virtual, FD-capable (mtu 72)": NotHere(
        "root and the kernel's vcan module (not on these machines)", _VCAN_VM),
    "ip link set can0 type can bitrate 1000000 restart-ms 100 && ip link set can0 up": NotHere(
        "root and a CAN interface can0", "what can-setup.sh classic runs: "
        "tests/operator/test_deploy.py::test_can_setup_covers_classic_fd_and_vcan"),
    "ip link set can0 type can bitrate 1000000 dbitrate 5000000 fd on restart-ms 100 && ip "
    "link set can0 up": NotHere(
        "root and a CAN FD interface can0", "what can-setup.sh fd runs: "
        "tests/operator/test_deploy.py::test_can_setup_covers_classic_fd_and_vcan"),
    "modprobe vcan && ip link add dev vcan0 type vcan && ip link set vcan0 mtu 72 && ip link "
    "set vcan0 up": NotHere("root and the kernel's vcan module", _VCAN_VM),
    # the simulated lab and the two-process recipe: long-running servers and their clients
    ".venv/bin/piezo-ilc lab": NotHere(_LAB_WHY, _LAB_TEST),
    "piezo-ilc watch": NotHere(_LAB_WHY, _LAB_TEST),
    "piezo-ilc status": NotHere(_LAB_WHY, _LAB_TEST),
    "piezo-ilc move x --to -20e-6": NotHere(_LAB_WHY, _LAB_TEST),
    "piezo-ilc estop x": NotHere(_LAB_WHY, _LAB_TEST),
    "piezo-ilc clear-fault x": NotHere(_LAB_WHY, _LAB_TEST),
    'piezo-ilc sim --serve-bus 54701 --node-id 1 --fd      # terminal 1: prints "sim board '
    'ready"': NotHere(_LAB_WHY, _TWO_PROCESS_TEST),
    "piezo-ilc daemon --config daemon.toml                 # terminal 2": NotHere(
        _LAB_WHY, _TWO_PROCESS_TEST),
}


def _environment(directory: Path) -> dict[str, str]:
    env = {k: v for k, v in os.environ.items() if k not in ("PYTHONPATH", "EDITOR")}
    env["PATH"] = f"{VENV / 'bin'}{os.pathsep}{env.get('PATH', '')}"  # bare `piezo-ilc` too
    env["HOME"] = str(directory)  # nothing lands in the user's home
    env["COLUMNS"] = "80"
    return env


def _run(command: str, directory: Path, plan: Run) -> subprocess.CompletedProcess[str]:
    link = directory / ".venv"
    if not link.exists():
        link.symlink_to(VENV, target_is_directory=True)
    benchmarks = directory / "benchmarks"  # the docs run benchmarks from the checkout's root
    if not benchmarks.exists():
        benchmarks.symlink_to(VENV.parent / "benchmarks", target_is_directory=True)
    began = time.monotonic()
    run = subprocess.run(["bash", "-c", f"set -eo pipefail\n{command}"], cwd=directory,
                         env=_environment(directory), capture_output=True, text=True,
                         timeout=plan.timeout_s, check=False)
    print(f"{time.monotonic() - began:6.1f} s  exit {run.returncode}  {command}")
    assert run.returncode == 0, f"{command}\n{run.stdout[-2000:]}\n{run.stderr[-2000:]}"
    return run


def test_every_documented_command_has_a_plan() -> None:
    commands = documented()
    missing = sorted(c for c in commands if c not in PLANS)
    stale = sorted(c for c in PLANS if c not in commands)
    assert not missing, "add these documented commands to PLANS (run or say why not):\n" + (
        "\n".join(f"{commands[c]}: {c!r}" for c in missing))
    assert not stale, "these PLANS entries are no longer in the docs:\n" + "\n".join(stale)
    for command, plan in PLANS.items():
        if isinstance(plan, NotHere):
            assert plan.reason and plan.covered_by, command
    print(f"{len(commands)} documented commands: "
          f"{sum(isinstance(p, Run) for p in PLANS.values())} run here, "
          f"{sum(isinstance(p, NotHere) for p in PLANS.values())} not (reasons in PLANS)")


def test_the_extraction_joins_continuations_and_loops() -> None:
    text = ("```bash\n# a comment\nls \\\n  -l\nfor n in a b; do\n  echo $n\ndone\n```\n"
            "```python\nprint(1)\n```\n")
    assert shell_commands(text) == ["ls -l", "for n in a b; do\necho $n\ndone"]


def _params() -> list[object]:
    return [
        pytest.param(command, plan, id=re.sub(r"\s+", " ", command)[:60],
                     marks=[pytest.mark.slow] if plan.slow else [])
        for command, plan in PLANS.items() if isinstance(plan, Run)
    ]


@pytest.mark.timeout(900)
@pytest.mark.parametrize(("command", "plan"), _params())
def test_documented_command_runs(command: str, plan: Run, tmp_path: Path) -> None:
    if plan.setup is not None:
        plan.setup(tmp_path)
    run = _run(command, tmp_path, plan)
    if plan.check is not None:
        plan.check(tmp_path, run)
