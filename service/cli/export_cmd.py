"""`piezo-ilc export-trial LEDGER --trial N -o trial.npz`: one recorded trial for `learn`.

The ledger keeps a trial's raw telemetry as board time [s], unwrapped alpha [rad] and
encoder counts; `piezo-ilc learn` reads time, alpha and position [m]. This command turns
one into the other (counts times the actuator's metres per count), so a campaign recorded
by the daemon can be learned from offline: export-trial, learn, tables.
"""

from __future__ import annotations

import argparse
import os
import sys
import tempfile
from pathlib import Path
from typing import TYPE_CHECKING, Any

from piezo_ilc.service.trial_numbers import trial_index_of, trial_number

if TYPE_CHECKING:
    from piezo_ilc.service.ledger import Ledger, TrialRow

EXIT_OK = 0
EXIT_NOT_FOUND = 1  # the ledger has no such trial, or its raw samples were pruned
EXIT_BAD_INPUT = 2  # unreadable ledger or configuration, bad option


class ExportError(ValueError):
    """The trial cannot be exported (exit code attached)."""

    def __init__(self, message: str, exit_code: int) -> None:
        super().__init__(message)
        self.exit_code = exit_code


def register(subparsers: Any) -> None:
    """Add the ``export-trial`` sub-command."""
    parser = subparsers.add_parser(
        "export-trial",
        help="write one recorded trial of a ledger as .npz (t, alpha, position) for `learn`",
        description="Write the raw samples of one campaign trial stored in the daemon's "
        "ledger as an .npz with the 1-D arrays t [s, board time], alpha [rad, unwrapped] "
        "and position [m] that `piezo-ilc learn` reads. Trials are numbered from 1 within "
        "their campaign, as the console, `status` and `history` show them. Exit 0: "
        "written; 1: no such trial or its raw samples were pruned (the ledger keeps them "
        "for its newest trials, [ledger] raw_sample_retention_trials); 2: an unreadable "
        "ledger or configuration, or a bad option.",
    )
    parser.add_argument("ledger", type=Path, metavar="LEDGER",
                        help="the daemon's SQLite ledger (opened read-only)")
    parser.add_argument("--trial", type=int, required=True, metavar="N",
                        help="trial number within the campaign, from 1")
    parser.add_argument("--campaign", type=int, default=None, metavar="ID",
                        help="ledger id of the campaign (default: the newest one that has "
                        "trial N)")
    parser.add_argument("--actuator", default=None, metavar="NAME",
                        help="actuator (default: the only one; needed when there are several)")
    scale = parser.add_mutually_exclusive_group()
    scale.add_argument("--config", type=Path, default=None, metavar="DAEMON.toml",
                       help="daemon configuration whose actuator's metres_per_count turns "
                       "counts into metres")
    scale.add_argument("--metres-per-count", type=float, default=None, metavar="M",
                       help="encoder resolution [m] (default: the configuration default)")
    parser.add_argument("-o", "--output", type=Path, required=True, metavar="TRIAL.npz",
                        help="file to write (.npz)")
    parser.set_defaults(handler=_handle)


def _metres_per_count(args: argparse.Namespace, actuator: str) -> float:
    from piezo_ilc.service.config import DEFAULT_METRES_PER_COUNT, ConfigError, load_config

    if args.metres_per_count is not None:
        value = float(args.metres_per_count)
        if not (value > 0.0 and value < 1.0):
            raise ExportError(
                f"--metres-per-count must be in (0, 1) m, got {args.metres_per_count}",
                EXIT_BAD_INPUT)
        return value
    if args.config is None:
        return DEFAULT_METRES_PER_COUNT
    try:
        config = load_config(args.config)
    except (ConfigError, OSError) as exc:
        raise ExportError(f"cannot read {args.config}: {exc}", EXIT_BAD_INPUT) from exc
    for entry in config.actuators:
        if entry.name == actuator:
            return entry.metres_per_count
    raise ExportError(f"{args.config} has no actuator {actuator!r}", EXIT_BAD_INPUT)


def _find_trial(ledger: Ledger, actuator: str, number: int, campaign: int | None) -> TrialRow:
    from piezo_ilc.service.ledger import WindowKind

    index = trial_index_of(number)
    rows = [r for r in ledger.trial_rows(actuator, kind=WindowKind.CAMPAIGN)
            if r.trial_index == index and (campaign is None or r.campaign_id == campaign)]
    if not rows:
        where = "" if campaign is None else f" in campaign {campaign}"
        raise ExportError(f"{ledger.path} has no trial {number} of {actuator!r}{where}",
                          EXIT_NOT_FOUND)
    return rows[-1]  # the newest campaign's, or the last retry of it


def export_trial(args: argparse.Namespace) -> str:
    """Write the .npz; return the line to print (ExportError on any refusal)."""
    import numpy as np

    from piezo_ilc.service.ledger import Ledger, LedgerError
    from piezo_ilc.service.report import ReportError, ledger_actuators

    if args.trial < 1:
        raise ExportError(f"--trial counts from 1, got {args.trial}", EXIT_BAD_INPUT)
    if not args.ledger.is_file():
        raise ExportError(f"no ledger at {args.ledger}", EXIT_BAD_INPUT)
    try:
        names = ledger_actuators(args.ledger)
    except ReportError as exc:
        raise ExportError(str(exc), EXIT_BAD_INPUT) from exc
    actuator = args.actuator
    if actuator is None:
        if len(names) != 1:
            listed = ", ".join(names) or "none"
            raise ExportError(f"{args.ledger} has trials of {listed}: give --actuator NAME",
                              EXIT_BAD_INPUT)
        actuator = names[0]
    elif actuator not in names:
        raise ExportError(f"{args.ledger} has no trials of {actuator!r}", EXIT_NOT_FOUND)
    metres_per_count = _metres_per_count(args, actuator)
    try:
        ledger = Ledger(args.ledger, read_only=True)
    except LedgerError as exc:
        raise ExportError(f"cannot open ledger {args.ledger}: {exc}", EXIT_BAD_INPUT) from exc
    try:
        row = _find_trial(ledger, actuator, args.trial, args.campaign)
        raw = ledger.raw_samples(row.id)
    except LedgerError as exc:
        raise ExportError(f"{args.ledger}: {exc}", EXIT_BAD_INPUT) from exc
    finally:
        ledger.close()
    label = f"trial {trial_number(row.trial_index)} of campaign {row.campaign_id}"
    if raw is None:
        raise ExportError(f"{label} has no raw samples (pruned: the ledger keeps them for "
                          "its newest trials)", EXIT_NOT_FOUND)
    position = raw.counts.astype(np.float64) * metres_per_count
    _write_npz(args.output, t=raw.time_s, alpha=raw.alpha, position=position)
    return (f"wrote {label} ({actuator}, {raw.alpha.size} samples, "
            f"{row.mean_step_frequency_hz:g} Hz, {metres_per_count:.6g} m/count) to "
            f"{args.output}")


def _write_npz(path: Path, **arrays: Any) -> None:
    """np.savez into a temporary file beside ``path``, then rename over it."""
    import numpy as np

    directory = path.resolve().parent
    fd, temporary = tempfile.mkstemp(prefix=f".{path.name}.", suffix=".tmp", dir=directory)
    try:
        with os.fdopen(fd, "wb") as handle:
            np.savez(handle, **arrays)
            handle.flush()
            os.fsync(handle.fileno())
        os.replace(temporary, path)
    except BaseException:
        Path(temporary).unlink(missing_ok=True)
        raise


def _handle(args: argparse.Namespace) -> int:
    try:
        line = export_trial(args)
    except ExportError as exc:
        print(f"export-trial: {exc}", file=sys.stderr)
        return exc.exit_code
    except OSError as exc:
        print(f"export-trial: cannot write {args.output}: {exc.strerror or exc}",
              file=sys.stderr)
        return EXIT_BAD_INPUT
    print(line)
    return EXIT_OK
