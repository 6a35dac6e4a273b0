"""`piezo-ilc learn TRIAL --state STATE.json`: one learning update from a recorded trial."""

from __future__ import annotations

import argparse
import math
import sys
from pathlib import Path
from typing import TYPE_CHECKING, Any

from piezo_ilc.service.cli.tables_cmd import (
    add_learning_arguments,
    load_state,
    settings_from_args,
    write_atomically,
)

if TYPE_CHECKING:
    import numpy as np
    import numpy.typing as npt

TRIAL_HEADER = ("t_s", "alpha_rad", "position_m")
EXIT_REFUSED = 1  # the data cannot support an update (state untouched)
EXIT_BAD_INPUT = 2  # unreadable trial, state or configuration


class TrialFileError(ValueError):
    """A trial recording cannot be read or has the wrong layout."""


def register(subparsers: Any) -> None:
    """Add the ``learn`` sub-command."""
    parser = subparsers.add_parser(
        "learn",
        help="update a learning state from one trial recording",
        description="Read one trial (CSV with header t_s,alpha_rad,position_m, alpha "
        "unwrapped, any position offset; or .npz with arrays t, alpha, position), learn "
        "from it and rewrite STATE.json atomically (created from the configuration when "
        "missing). Prints the trial metrics. Exit 1 when the data cannot support an "
        "update (the state file is left untouched), 2 on unreadable input.",
    )
    parser.add_argument("trial", type=Path, help="trial recording (.csv or .npz)")
    parser.add_argument("--state", type=Path, required=True, help="learning state JSON")
    add_learning_arguments(parser)
    parser.set_defaults(handler=_handle)


def read_trial(path: Path) -> tuple[npt.NDArray[np.float64], npt.NDArray[np.float64]]:
    """(alpha, position) of a recording; TrialFileError on a bad file."""
    import numpy as np

    try:
        if path.suffix.lower() == ".npz":
            with np.load(path, allow_pickle=False) as archive:
                missing = [k for k in ("t", "alpha", "position") if k not in archive.files]
                if missing:
                    raise TrialFileError(f"{path}: missing arrays {missing}")
                alpha = np.asarray(archive["alpha"], dtype=np.float64)
                position = np.asarray(archive["position"], dtype=np.float64)
        else:
            with path.open(encoding="utf-8") as handle:
                header = tuple(part.strip() for part in handle.readline().strip().split(","))
                if header != TRIAL_HEADER:
                    raise TrialFileError(
                        f"{path}: header must be {','.join(TRIAL_HEADER)}, got {','.join(header)}"
                    )
                table = np.loadtxt(handle, delimiter=",", dtype=np.float64, ndmin=2)
            if table.shape[1] != 3:
                raise TrialFileError(f"{path}: expected 3 columns, got {table.shape[1]}")
            alpha, position = table[:, 1], table[:, 2]
    except TrialFileError:
        raise
    except (OSError, ValueError) as exc:
        raise TrialFileError(f"{path}: cannot read trial: {exc}") from exc
    if alpha.ndim != 1 or alpha.shape != position.shape:
        raise TrialFileError(f"{path}: alpha and position must be 1-D of equal length")
    return alpha, position


def _handle(args: argparse.Namespace) -> int:
    from piezo_ilc.service.config_files import SettingsFileError
    from piezo_ilc.service.learning import Learner, LearningError

    try:
        learner = Learner(settings_from_args(args).to_learning_config())
        state = load_state(learner, args.state) if args.state.exists() else learner.initial_state()
        alpha, position = read_trial(args.trial)
    except (SettingsFileError, LearningError, TrialFileError) as error:
        print(f"learn: {error}", file=sys.stderr)
        return EXIT_BAD_INPUT
    except OSError as error:
        print(f"learn: cannot read {args.state}: {error.strerror or error}", file=sys.stderr)
        return EXIT_BAD_INPUT
    try:
        outcome = learner.learn(state, alpha, position)
    except LearningError as error:
        print(f"learn: no update ({type(error).__name__}): {error}", file=sys.stderr)
        return EXIT_REFUSED
    try:
        write_atomically(args.state, outcome.state.to_json())
    except OSError as error:
        print(f"learn: cannot write {args.state}: {error}", file=sys.stderr)
        return EXIT_BAD_INPUT
    m = outcome.metrics
    print(f"trial {args.trial} -> iteration {outcome.state.iteration} ({args.state})")
    print(f"  samples              {m.sample_count}")
    cycles = m.alpha_coverage / (2.0 * math.pi)
    print(f"  alpha coverage       {m.alpha_coverage:.3f} rad ({cycles:.2f} cycles)")
    print(f"  rms error            {m.rms_error:.4e} m")
    print(f"  rms trend deviation  {m.rms_trend_deviation:.4e} m")
    print(f"  slope                {m.slope:.4e} m/rad")
    print(f"  max |error|          {m.max_abs_error:.4e} m")
    print(f"  fit condition        {outcome.fit.condition:.3g}")
    for limit in outcome.limited:
        print(
            f"  limited {limit.channel}: requested {limit.requested_min_v:.1f}…"
            f"{limit.requested_max_v:.1f} V, correction scaled by {limit.scale:.4f}"
        )
    return 0
