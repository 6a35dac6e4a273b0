"""`piezo-ilc report`: a PNG report of one actuator's learning, from the ledger."""

from __future__ import annotations

import argparse
import sys
from pathlib import Path
from typing import Any

EXIT_OK = 0
EXIT_NO_REPORT = 1


def register(subparsers: Any) -> None:
    parser = subparsers.add_parser(
        "report", help="PNG report (matplotlib) from a ledger",
        description="Draw one actuator's learning from the ledger as a PNG and print its "
        "full path. Without --out it is report.png in the current directory. Trials are "
        "numbered from 1. Exit 1: no report (no ledger, no trials, unknown trial); 2: a "
        "bad option.")
    parser.add_argument("ledger", type=Path, help="the daemon's SQLite ledger")
    parser.add_argument("--out", type=Path, default=None, metavar="PNG",
                        help="PNG to write (default: report.png in the current directory)")
    parser.add_argument("--actuator", help="actuator to report on (default: the first)")
    parser.add_argument(
        "--trials",
        help="comma-separated trial numbers (from 1, as panel (a) counts them) for the "
        "alpha/time panels (default: first, middle and last with raw samples)",
    )
    parser.set_defaults(handler=run)


def run(args: argparse.Namespace) -> int:
    from piezo_ilc.service.report import ReportError, build_report

    trials = None
    if args.trials:
        try:
            trials = [int(t) for t in args.trials.split(",") if t.strip()]
        except ValueError:
            print(f"piezo-ilc report: --trials: not integers: {args.trials!r}", file=sys.stderr)
            return 2
    out = Path("report.png") if args.out is None else args.out
    try:
        path = build_report(args.ledger, out, actuator=args.actuator, trials=trials)
    except ReportError as exc:
        print(f"piezo-ilc report: {exc}", file=sys.stderr)
        return EXIT_NO_REPORT
    where = "" if args.out is not None else " (the current directory: --out PNG to choose)"
    print(f"report: {path.resolve()}{where}")
    return EXIT_OK
