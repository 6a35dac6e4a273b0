"""`piezo-ilc learn TRIAL --state STATE.json`: one rate-aware learning update from a recording."""

from __future__ import annotations

import argparse
import math
import sys
import zipfile
import zlib
from pathlib import Path
from typing import TYPE_CHECKING, Any

from piezo_ilc.service.cli.tables_cmd import (
    EXIT_BAD_INPUT,
    add_learning_arguments,
    load_state,
    read_state_text,
    settings_from_args,
    write_atomically,
)

if TYPE_CHECKING:
    import numpy as np
    import numpy.typing as npt

    from piezo_ilc.service.learning import RateAwareLearner, RateAwareOutcome, RateAwareState

TRIAL_HEADER = ("t_s", "alpha_rad", "position_m")
NPZ_ARRAYS = ("t", "alpha", "position")
EXIT_REFUSED = 1  # the data cannot support an update (state untouched)
MAX_TRIAL_SAMPLES = 20_000_000  # as the learning core: one recording is one trial
MAX_CSV_BYTES = 2 << 30  # about 60 bytes a row: room for MAX_TRIAL_SAMPLES rows
NPY_MAGIC = b"\x93NUMPY"


class TrialFileError(ValueError):
    """A trial recording cannot be read or has the wrong layout."""


def register(subparsers: Any) -> None:
    """Add the ``learn`` sub-command."""
    parser = subparsers.add_parser(
        "learn",
        help="update a learning state from one trial recording",
        description="Read one trial recording at any step-frequency profile (constant, "
        "stepped, ramps; the step frequency follows from the time column), update every "
        "knot of the rate-aware model it excites and rewrite STATE.json atomically "
        "(created from the configuration when missing). Prints the trial's metrics, "
        "overall and per step frequency, and what was updated, shrunk or refused. "
        "Exit 0: updated; 1: the data cannot support an update (state untouched); 2: an "
        "unreadable or invalid recording, state, configuration or option.",
    )
    parser.add_argument(
        "trial", type=Path, metavar="TRIAL",
        help="recording: CSV with header t_s,alpha_rad,position_m (time [s] strictly "
        "increasing, alpha [rad] unwrapped, position [m] with any offset), or .npz with "
        "1-D arrays t, alpha, position",
    )
    parser.add_argument(
        "--state", type=Path, required=True, metavar="STATE.json",
        help="learning state to update (created when it does not exist)",
    )
    parser.add_argument(
        "--from-single-table", type=float, default=None, metavar="HZ",
        help="STATE.json is a single-table state (format version 1 or 2): convert it to "
        "one knot at this step frequency [Hz] (the one it was learned at) before learning",
    )
    add_learning_arguments(parser)
    parser.set_defaults(handler=_handle)


def _npy_member(archive: zipfile.ZipFile, name: str, path: Path) -> npt.NDArray[np.float64]:
    """One 1-D numeric array of an .npz, its size checked before anything is allocated."""
    import numpy as np

    member = f"{name}.npy"
    info = archive.getinfo(member)
    limit = 8 * MAX_TRIAL_SAMPLES + 4096  # float64 data and the header
    if info.file_size > limit:
        raise TrialFileError(
            f"{path}: array {name} unpacks to {info.file_size} bytes, more than a trial of "
            f"{MAX_TRIAL_SAMPLES} samples holds"
        )
    with archive.open(member) as handle:
        if handle.read(len(NPY_MAGIC)) != NPY_MAGIC:
            raise TrialFileError(f"{path}: {member} is not a numpy array")
        major = handle.read(2)[0]
        reader = np.lib.format.read_array_header_1_0 if major == 1 else (
            np.lib.format.read_array_header_2_0
        )
        shape, _, dtype = reader(handle)
        if dtype.fields is not None or dtype.kind not in "fiu" or dtype.itemsize > 8:
            raise TrialFileError(
                f"{path}: array {name} has dtype {dtype}; it must hold plain numbers"
            )
        if len(shape) != 1 or shape[0] > MAX_TRIAL_SAMPLES:
            raise TrialFileError(
                f"{path}: array {name} has shape {shape}; it must be 1-D with at most "
                f"{MAX_TRIAL_SAMPLES} samples"
            )
        data = handle.read(shape[0] * dtype.itemsize)
    if len(data) != shape[0] * dtype.itemsize:
        raise TrialFileError(f"{path}: array {name} is truncated")
    return np.frombuffer(data, dtype=dtype).astype(np.float64)


def _read_npz(path: Path) -> tuple[npt.NDArray[np.float64], ...]:
    with path.open("rb") as handle:
        start = handle.read(len(NPY_MAGIC))
    if start == NPY_MAGIC:
        raise TrialFileError(
            f"{path} is a single .npy array, not an .npz archive: save the three arrays "
            "with numpy.savez(path, t=..., alpha=..., position=...)"
        )
    if not zipfile.is_zipfile(path):
        raise TrialFileError(f"{path} is not an .npz archive (not a zip file)")
    with zipfile.ZipFile(path) as archive:
        members = set(archive.namelist())
        missing = [n for n in NPZ_ARRAYS if f"{n}.npy" not in members]
        if missing:
            raise TrialFileError(f"{path}: missing arrays {missing} (needs t, alpha, position)")
        return tuple(_npy_member(archive, name, path) for name in NPZ_ARRAYS)


def _read_csv(path: Path) -> tuple[npt.NDArray[np.float64], ...]:
    import numpy as np

    size = path.stat().st_size
    if size > MAX_CSV_BYTES:
        raise TrialFileError(f"{path} is {size} bytes, more than a trial recording holds")
    with path.open(encoding="utf-8") as handle:
        header = tuple(part.strip() for part in handle.readline().strip().split(","))
        if header != TRIAL_HEADER:
            raise TrialFileError(
                f"{path}: the header must be {','.join(TRIAL_HEADER)}, got "
                f"{','.join(header)[:80]}"
            )
        table = np.loadtxt(handle, delimiter=",", dtype=np.float64, ndmin=2)
    if table.shape[1] != 3:
        raise TrialFileError(f"{path}: expected 3 columns, got {table.shape[1]}")
    return table[:, 0], table[:, 1], table[:, 2]


def read_trial(path: Path) -> tuple[npt.NDArray[np.float64], ...]:
    """(time, alpha, position) of a recording; TrialFileError on a bad file."""
    try:
        if path.suffix.lower() == ".npz":
            t, alpha, position = _read_npz(path)
        else:
            t, alpha, position = _read_csv(path)
    except TrialFileError:
        raise
    except UnicodeDecodeError as exc:
        raise TrialFileError(f"{path} is not a CSV text file (not UTF-8 at byte {exc.start})") \
            from None
    except (OSError, ValueError, KeyError, EOFError, zipfile.BadZipFile, zlib.error,
            NotImplementedError) as exc:
        reason = exc.strerror if isinstance(exc, OSError) and exc.strerror else str(exc)
        raise TrialFileError(f"{path}: cannot read the trial: {reason}") from None
    if not (t.shape == alpha.shape == position.shape):
        raise TrialFileError(
            f"{path}: t, alpha and position must have equal lengths, got {t.shape[0]}, "
            f"{alpha.shape[0]}, {position.shape[0]}"
        )
    return t, alpha, position


def _initial(args: argparse.Namespace, learner: RateAwareLearner) -> RateAwareState:
    """The state to learn from: the file's, a converted single-table state, or a new one."""
    from piezo_ilc.service.learning import LearningState, StateMismatch, migrate_single_table

    if not args.state.exists():
        if args.from_single_table is not None:
            raise StateMismatch(f"--from-single-table: {args.state} does not exist")
        return learner.initial_state()
    if args.from_single_table is None:
        return load_state(learner, args.state)
    frequency = args.from_single_table
    if not (math.isfinite(frequency) and frequency != 0.0):
        raise StateMismatch(f"--from-single-table needs a non-zero frequency, got {frequency}")
    single = LearningState.from_json(read_state_text(args.state), learner.learning)
    return migrate_single_table(single, frequency, learner.config)


def _print_outcome(args: argparse.Namespace, outcome: RateAwareOutcome) -> None:
    m = outcome.metrics
    direction = "forwards" if outcome.direction > 0 else "backwards"
    print(f"trial {args.trial} -> iteration {outcome.state.iteration} ({args.state})")
    print(f"  samples              {m.sample_count} at {outcome.sample_rate_hz:.6g} Hz, "
          f"{outcome.used_samples} used, walking {direction}")
    cycles = m.alpha_coverage / (2.0 * math.pi)
    print(f"  alpha coverage       {m.alpha_coverage:.3f} rad ({cycles:.2f} cycles)")
    print(f"  rms error            {m.rms_error:.4e} m (offset removed)")
    print(f"  rms trend deviation  {m.rms_trend_deviation:.4e} m")
    print(f"  slope                {m.slope:.4e} m/rad")
    print(f"  max |error|          {m.max_abs_error:.4e} m")
    print(f"  fit condition        {outcome.fit.condition:.3g}")
    print(f"  noise gain           {outcome.fit.noise_gain:.3g} (least squares "
          f"{outcome.fit.least_squares_noise_gain:.3g})")
    if len(outcome.frequency_metrics) > 1:
        for fm in outcome.frequency_metrics:
            print(f"  at {fm.frequency_hz:8.4g} Hz        rms error {fm.metrics.rms_error:.4e} m, "
                  f"rms trend deviation {fm.metrics.rms_trend_deviation:.4e} m "
                  f"({fm.metrics.sample_count} samples)")
    for knot in outcome.knots:
        action = "created" if knot.created else ("updated" if knot.updated else "kept")
        detail = f": {knot.reason}" if knot.reason else ""
        print(f"  knot {knot.frequency_hz:8.4g} Hz     {action} ({knot.samples:.0f} samples)"
              f"{detail}")
    for note in outcome.notes:
        if not any(note.endswith(k.reason) for k in outcome.knots if k.reason):
            print(f"  note                 {note}")
    for limited in outcome.limited:
        limit = limited.limit
        print(f"  limited {limit.channel} at {limited.frequency_hz:g} Hz: requested "
              f"{limit.requested_min_v:.1f}…{limit.requested_max_v:.1f} V, correction scaled "
              f"by {limit.scale:.4f}")


def _handle(args: argparse.Namespace) -> int:
    from piezo_ilc.service.config_files import SettingsFileError
    from piezo_ilc.service.learning import (
        IllConditioned,
        IncompleteCycleCoverage,
        LearningError,
        RateAwareLearner,
        TooFewDistinctAngles,
        TooFewSamples,
    )

    try:
        learner = RateAwareLearner(settings_from_args(args).to_rate_aware_config())
        state = _initial(args, learner)
        t, alpha, position = read_trial(args.trial)
    except (SettingsFileError, LearningError, TrialFileError) as error:
        print(f"learn: {error}", file=sys.stderr)
        return EXIT_BAD_INPUT
    except OSError as error:
        print(f"learn: cannot read {error.filename or args.state}: {error.strerror or error}",
              file=sys.stderr)
        return EXIT_BAD_INPUT
    try:
        outcome = learner.learn(state, t, alpha, position)
    except (TooFewSamples, IncompleteCycleCoverage, TooFewDistinctAngles, IllConditioned) as error:
        print(f"learn: no update ({type(error).__name__}): {error}", file=sys.stderr)
        return EXIT_REFUSED
    except LearningError as error:
        print(f"learn: {args.trial}: {error}", file=sys.stderr)
        return EXIT_BAD_INPUT
    try:
        write_atomically(args.state, outcome.state.to_json())
    except OSError as error:
        print(f"learn: cannot write {args.state}: {error.strerror or error}", file=sys.stderr)
        return EXIT_BAD_INPUT
    _print_outcome(args, outcome)
    return 0
