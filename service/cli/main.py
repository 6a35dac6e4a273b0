"""Entry point of `piezo-ilc`: builds the argument parser from the sub-command modules.

Each module in ``COMMAND_MODULES`` defines ``register(subparsers)``, which adds its
sub-commands and sets ``handler`` (a callable taking the parsed namespace and returning
an exit code). Modules import their heavy dependencies inside the handler so that
``piezo-ilc --help`` stays fast.
"""

from __future__ import annotations

import argparse
import importlib
import importlib.util
import sys
from collections.abc import Callable, Sequence

COMMAND_MODULES = (
    "piezo_ilc.service.cli.tables_cmd",
    "piezo_ilc.service.cli.learn_cmd",
    "piezo_ilc.service.cli.sim_cmd",
    "piezo_ilc.service.cli.daemon_cmd",
    "piezo_ilc.service.cli.operator_cmd",
    "piezo_ilc.service.cli.watch_cmd",
    "piezo_ilc.service.cli.report_cmd",
    "piezo_ilc.service.cli.demo_cmd",
    "piezo_ilc.service.cli.experiment_cmd",
)

Handler = Callable[[argparse.Namespace], int]


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(
        prog="piezo-ilc",
        description="Piezo stepper controller: alpha-domain learning of walking waveforms.",
    )
    subparsers = parser.add_subparsers(dest="command", metavar="COMMAND", required=True)
    for name in COMMAND_MODULES:
        if importlib.util.find_spec(name) is None:
            continue
        module = importlib.import_module(name)
        module.register(subparsers)
    return parser


def main(argv: Sequence[str] | None = None) -> int:
    parser = build_parser()
    args = parser.parse_args(argv)
    handler: Handler = args.handler
    try:
        return handler(args)
    except KeyboardInterrupt:
        print("interrupted", file=sys.stderr)
        return 130


if __name__ == "__main__":
    sys.exit(main())
