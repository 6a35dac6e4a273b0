"""`piezo-ilc report`: a PNG report of one actuator's learning, from the ledger."""

from __future__ import annotations

import argparse
import sys
from pathlib import Path
from typing import Any

EXIT_OK = 0
EXIT_NO_REPORT = 1


def register(subparsers: Any) -> None:
    parser = subparsers.add_parser("report", help="PNG report (matplotlib) from a ledger")
    parser.add_argument("ledger", type=Path, help="the daemon's SQLite ledger")
    parser.add_argument("--out", type=Path, default=Path("report.png"), help="PNG to write")
    parser.add_argument("--actuator", help="actuator to report on (default: the first)")
    parser.add_argument(
        "--trials",
        help="comma-separated trial numbers for the alpha/time panels (default: first, "
        "middle and last with raw samples)",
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
    try:
        path = build_report(args.ledger, args.out, actuator=args.actuator, trials=trials)
    except ReportError as exc:
        print(f"piezo-ilc report: {exc}", file=sys.stderr)
        return EXIT_NO_REPORT
    print(f"report: {path}")
    return EXIT_OK
