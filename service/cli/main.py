"""Entry point of `piezo-ilc`: builds the argument parser from the sub-command modules.

Each module in ``COMMAND_MODULES`` defines ``register(subparsers)``, which adds its
sub-commands and sets ``handler`` (a callable taking the parsed namespace and returning
an exit code). Modules import their heavy dependencies inside the handler so that
``piezo-ilc --help`` stays fast. A module that is missing or fails to import is a broken
installation: every command refuses to run and says which module and why (exit 70),
rather than the command vanishing from the help.
"""

from __future__ import annotations

import argparse
import importlib
import re
import sys
from collections.abc import Callable, Sequence
from typing import Any

DISTRIBUTION = "piezo-ilc"
COMMAND_MODULES = (
    "piezo_ilc.service.cli.tables_cmd",
    "piezo_ilc.service.cli.learn_cmd",
    "piezo_ilc.service.cli.export_cmd",
    "piezo_ilc.service.cli.sim_cmd",
    "piezo_ilc.service.cli.daemon_cmd",
    "piezo_ilc.service.cli.operator_cmd",
    "piezo_ilc.service.cli.watch_cmd",
    "piezo_ilc.service.cli.report_cmd",
    "piezo_ilc.service.cli.demo_cmd",
    "piezo_ilc.service.cli.lab_cmd",
    "piezo_ilc.service.cli.experiment_cmd",
)
EXIT_BROKEN_INSTALL = 70  # sysexits EX_SOFTWARE: a command module cannot be loaded

Handler = Callable[[argparse.Namespace], int]


class BrokenCommandModule(RuntimeError):
    """A command module is missing, fails to import, or has no ``register``."""


def version() -> str:
    """The installed distribution's version (``unknown`` when run from an uninstalled tree)."""
    import importlib.metadata

    try:
        return importlib.metadata.version(DISTRIBUTION)
    except importlib.metadata.PackageNotFoundError:
        return "unknown (not installed)"


# A negative number in decimal or scientific notation (-40e-6, -1.5E+3, -.5): argparse's own
# pattern (Python 3.11) knows only -40 and -0.5, so "--to -40e-6" failed with "expected one
# argument". The parser has no option that looks like a number, so this is unambiguous.
NEGATIVE_NUMBER = re.compile(r"^-(\d+\.?\d*|\.\d+)([eE][-+]?\d+)?$")


class CommandLineParser(argparse.ArgumentParser):
    """An ArgumentParser (and, as the class of its sub-parsers, every command's) that takes
    a negative number in scientific notation as an option's value: ``--to -40e-6``."""

    def __init__(self, *args: Any, **kwargs: Any) -> None:
        super().__init__(*args, **kwargs)
        self._negative_number_matcher = NEGATIVE_NUMBER


class _VersionAction(argparse.Action):
    """``--version``: the version is looked up when asked for, not while the parser is built
    (importlib.metadata costs ~50 ms that every other command would pay)."""

    def __init__(self, option_strings: Sequence[str], dest: str, help: str | None = None) -> None:
        super().__init__(option_strings, dest, nargs=0, default=argparse.SUPPRESS, help=help)

    def __call__(
        self,
        parser: argparse.ArgumentParser,
        namespace: argparse.Namespace,
        values: object,
        option_string: str | None = None,
    ) -> None:
        print(f"{parser.prog} {version()}")  # on stdout, as argparse's own version action
        parser.exit()


def _register(name: str, subparsers: argparse._SubParsersAction[CommandLineParser]) -> None:
    try:
        module = importlib.import_module(name)
    except Exception as exc:  # any failure at import time is the same broken install
        raise BrokenCommandModule(
            f"command module {name} cannot be imported: {type(exc).__name__}: {exc}"
        ) from exc
    register = getattr(module, "register", None)
    if not callable(register):
        raise BrokenCommandModule(f"command module {name} has no register(subparsers)")
    register(subparsers)


def build_parser(modules: Sequence[str] = COMMAND_MODULES) -> argparse.ArgumentParser:
    """The full parser; raises BrokenCommandModule naming the first module that fails."""
    parser = CommandLineParser(
        prog="piezo-ilc",
        description="Piezo stepper controller: alpha-domain learning of walking waveforms.",
    )
    parser.add_argument(
        "--version", action=_VersionAction, help="print the installed version and exit"
    )
    subparsers = parser.add_subparsers(dest="command", metavar="COMMAND", required=True)
    for name in modules:
        _register(name, subparsers)
    return parser


def main(argv: Sequence[str] | None = None) -> int:
    try:
        parser = build_parser()
    except BrokenCommandModule as exc:
        print(f"piezo-ilc: broken installation: {exc}", file=sys.stderr)
        return EXIT_BROKEN_INSTALL
    args = parser.parse_args(argv)
    handler: Handler = args.handler
    try:
        return handler(args)
    except KeyboardInterrupt:
        print("interrupted", file=sys.stderr)
        return 130


if __name__ == "__main__":
    sys.exit(main())
