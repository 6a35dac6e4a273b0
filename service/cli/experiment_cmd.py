"""`piezo-ilc experiment NAME`: run a named offline experiment (plant + learning core)."""

from __future__ import annotations

import argparse
import sys
from pathlib import Path
from typing import Any


def experiment_name(text: str) -> str:
    """argparse type: ``list`` or a registered experiment's name.

    The registry (plant, scipy: ~2 s to import) is loaded here, when an ``experiment``
    command line is parsed, never while the parser is built: every other command starts
    without it.
    """
    from piezo_ilc.service.experiments.registry import EXPERIMENTS

    if text != "list" and text not in EXPERIMENTS:
        raise argparse.ArgumentTypeError(
            f"unknown experiment {text!r}: choose list, {', '.join(EXPERIMENTS)}"
        )
    return text


def register(subparsers: Any) -> None:
    """Add the ``experiment`` sub-command (without importing the registry)."""
    parser = subparsers.add_parser(
        "experiment",
        help="run a named offline experiment (writes a CSV and a PNG)",
        description="Run a named experiment on the simulated plant with the learning core "
        "(no bus). Writes per-trial figures as CSV and plots as PNG. "
        "`piezo-ilc experiment list` lists the experiments.",
    )
    parser.add_argument(
        "name", type=experiment_name, metavar="NAME",
        help="experiment name, or list to name and describe them",
    )
    parser.add_argument(
        "--seed", type=int, default=None, metavar="S",
        help="base seed (trial j runs with seed S*1000 + j; printed and in the CSV; "
        "default: the registry's)",
    )
    parser.add_argument(
        "--out", type=Path, default=None, metavar="DIR",
        help="output directory (default runs/experiments/<name>/)",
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
        DEFAULT_SEED,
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
        seed=DEFAULT_SEED if args.seed is None else args.seed, out_dir=out_dir,
        actuators=tuple(args.actuator or ()),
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
