"""`piezo-ilc experiment NAME`: run a named offline experiment (plant + learning core)."""

from __future__ import annotations

import argparse
import sys
from pathlib import Path
from typing import Any


def register(subparsers: Any) -> None:
    """Add the ``experiment`` sub-command."""
    from piezo_ilc.service.experiments.registry import DEFAULT_OUT_ROOT, DEFAULT_SEED, EXPERIMENTS

    parser = subparsers.add_parser(
        "experiment",
        help="run a named offline experiment (writes a CSV and a PNG)",
        description="Run a named experiment on the simulated plant with the learning core "
        "(no bus). Writes per-trial figures as CSV and plots as PNG. "
        "`piezo-ilc experiment list` lists the experiments.",
    )
    parser.add_argument(
        "name", choices=["list", *EXPERIMENTS], metavar="NAME",
        help=f"experiment ({', '.join(EXPERIMENTS)}), or list to describe them",
    )
    parser.add_argument(
        "--seed", type=int, default=DEFAULT_SEED, metavar="S",
        help="base seed (trial j runs with seed S*1000 + j; printed and in the CSV)",
    )
    parser.add_argument(
        "--out", type=Path, default=None, metavar="DIR",
        help=f"output directory (default {DEFAULT_OUT_ROOT}/<name>/)",
    )
    parser.add_argument(
        "--quiet", action="store_true",
        help="no progress lines on standard error while the experiment runs",
    )
    parser.add_argument(
        "--actuator", action="append", default=None, metavar="NAME_OR_TOML",
        help="simulated actuator (default, stiff-hysteretic or a TOML path); repeatable",
    )
    parser.set_defaults(handler=_handle)


def _handle(args: argparse.Namespace) -> int:
    import time

    from piezo_ilc.service.experiments.errors import ExperimentError
    from piezo_ilc.service.experiments.registry import (
        DEFAULT_OUT_ROOT,
        EXPERIMENTS,
        ExperimentOptions,
        run_experiment,
    )
    from piezo_ilc.service.experiments.runner import SEED_STRIDE

    if args.name == "list":
        width = max(len(name) for name in EXPERIMENTS)
        for spec in EXPERIMENTS.values():
            print(f"{spec.name:<{width}}  {spec.summary}")
        return 0
    out_dir = args.out if args.out is not None else DEFAULT_OUT_ROOT / args.name
    started = time.monotonic()

    def progress(line: str) -> None:
        print(f"[{time.monotonic() - started:6.1f} s] {line}", file=sys.stderr, flush=True)

    options = ExperimentOptions(
        seed=args.seed, out_dir=out_dir, actuators=tuple(args.actuator or ()),
        progress=None if args.quiet else progress,
    )
    print(
        f"experiment {args.name}: seed {options.seed} (trial j runs with seed "
        f"{options.seed}·{SEED_STRIDE} + j, listed per trial in the CSV), output {out_dir}/"
    )
    try:
        result = run_experiment(args.name, options)
    except ExperimentError as error:
        print(f"experiment {args.name} failed: {error}", file=sys.stderr)
        return 2
    if result.summary:
        print(result.summary)
    for path in [*result.csv_paths, *result.png_paths]:
        print(f"wrote {path}")
    return 0
