"""`piezo-ilc tables`: write the waveform tables the board runs at a step frequency, as CSV.

Also holds what `piezo-ilc learn` shares with it: the learning options (``--config``,
``--actuator`` and the overrides), reading a learning state, writing files atomically.
"""

from __future__ import annotations

import argparse
import math
import os
import sys
import tempfile
from pathlib import Path
from typing import TYPE_CHECKING, Any

if TYPE_CHECKING:
    from piezo_ilc.service.learning import RateAwareLearner, RateAwareState
    from piezo_ilc.service.learning_config import LearningSettings

CSV_HEADER = "alpha_rad,c1_V,c2_V,s1_V,s2_V,contact1,contact2"
EXIT_BAD_INPUT = 2  # unreadable or invalid file, state, configuration or option

# command-line option -> LearningSettings field, with type, metavar and help
_OVERRIDES: tuple[tuple[str, str, type, str, str], ...] = (
    ("--step-size", "step_size", float, "KAPPA", "step size kappa [m/rad]"),
    ("--shear-gain", "shear_gain", float, "C_HAT", "model shear gain c_hat [m/V]"),
    ("--learning-gain", "learning_gain", float, "GAMMA",
     "learning gain gamma [V/m] (0 < gamma*c_hat < 2)"),
    ("--gain-ratio", "gain_ratio", float, "RATIO",
     "gamma*c_hat in (0, 2), used when --learning-gain is not given"),
    ("--harmonics", "harmonics", int, "M", "Fourier harmonics M, 0..1024 (0 = none)"),
    ("--table-length", "table_length", int, "L",
     "table entries L, a power of two in 256..4096"),
    ("--voltage-max", "voltage_max", float, "VOLTS", "symmetric voltage range [V]"),
    ("--rbf-count", "rbf_count", int, "N",
     "periodic radial basis functions, 0..4096 (0 = none)"),
    ("--rbf-width", "rbf_width", float, "RAD", "RBF width [rad] (0 = half the spacing)"),
    ("--forgetting", "forgetting", float, "Q", "forgetting factor q in (0, 1], every parameter"),
    ("--forgetting-cutoff", "forgetting_cutoff_harmonic", int, "I_C",
     "harmonic i_c above which q rolls off as q*(i_c/i)^2"),
    ("--noise-gain-limit", "noise_gain_limit", float, "G",
     "most RMS noise an update may add per unit of measurement noise, (0, 10]"),
    ("--min-samples-per-parameter", "min_samples_per_parameter", float, "N",
     "samples a knot needs per parameter before it is updated, 1..1000"),
    ("--knot-tolerance", "knot_tolerance", float, "FRACTION",
     "step frequencies within this relative distance share a knot, (0, 0.25]"),
    ("--knot-spacing", "knot_spacing", float, "RATIO",
     "largest frequency ratio between knots a ramp trial places, (1, 100]"),
    ("--max-knots", "max_knots", int, "N", "knots per walking direction, 1..64"),
)


def add_learning_arguments(parser: argparse.ArgumentParser) -> None:
    """``--config FILE``, ``--actuator NAME`` and per-parameter overrides."""
    parser.add_argument(
        "--config",
        type=Path,
        default=None,
        metavar="FILE",
        help="TOML file with the learning parameters: a [learning] table, or a daemon "
        "configuration whose [actuators.learning] table is used (default: built-in values)",
    )
    parser.add_argument(
        "--actuator",
        default=None,
        metavar="NAME",
        help="with a daemon configuration of several actuators: the one whose learning "
        "parameters to use",
    )
    group = parser.add_argument_group("overrides of the configuration")
    for option, field, kind, metavar, text in _OVERRIDES:
        group.add_argument(
            option, dest=f"set_{field}", type=kind, default=None, metavar=metavar, help=text
        )


def settings_from_args(args: argparse.Namespace) -> LearningSettings:
    """LearningSettings from ``--config``/``--actuator`` and overrides (SettingsFileError)."""
    from piezo_ilc.service.learning_config import load_learning_settings

    overrides: dict[str, Any] = {
        field: getattr(args, f"set_{field}") for _, field, _, _, _ in _OVERRIDES
    }
    return load_learning_settings(args.config, overrides, args.actuator)


def read_state_text(path: Path) -> str:
    """A state file's text, bounded and decoded (StateMismatch/OSError on a wrong file)."""
    from piezo_ilc.service.learning import StateMismatch
    from piezo_ilc.service.learning.rate_model import MAX_STATE_CHARACTERS

    size = path.stat().st_size
    if size > MAX_STATE_CHARACTERS:
        raise StateMismatch(
            f"{path}: {size} bytes, but a learning state is at most {MAX_STATE_CHARACTERS}"
        )
    try:
        return path.read_bytes().decode("utf-8")
    except UnicodeDecodeError as exc:
        raise StateMismatch(
            f"{path}: not a learning state (not UTF-8 text at byte {exc.start})"
        ) from None


def load_state(learner: RateAwareLearner, path: Path) -> RateAwareState:
    """The rate-aware state stored at ``path``, checked against the learner's configuration."""
    from piezo_ilc.service.learning import RateAwareState, StateMismatch

    text = read_state_text(path)
    try:
        return RateAwareState.from_json(text, learner.config)
    except StateMismatch as exc:
        raise type(exc)(f"{path}: {exc}") from None


def write_atomically(path: Path, text: str) -> None:
    """Write to a temporary file next to ``path``, fsync, then rename over it."""
    directory = path.resolve().parent
    fd, temporary = tempfile.mkstemp(prefix=f".{path.name}.", suffix=".tmp", dir=directory)
    try:
        with os.fdopen(fd, "w", encoding="utf-8") as handle:
            handle.write(text)
            handle.flush()
            os.fsync(handle.fileno())
        os.replace(temporary, path)
    except BaseException:
        Path(temporary).unlink(missing_ok=True)
        raise


def register(subparsers: Any) -> None:
    """Add the ``tables`` sub-command."""
    parser = subparsers.add_parser(
        "tables",
        help="write the waveform tables the board runs at a step frequency, as CSV",
        description="Write the waveform lookup tables as CSV with the header "
        f"{CSV_HEADER}, one row per entry, alpha_i = 2*pi*i/L. Without --state the "
        "nominal tables of the configuration are written; with a learned (rate-aware) "
        "state the tables the board runs at the constant step frequency --f-alpha: the "
        "blend of the two knots around it, linear in ln|f|, or the outermost knot beyond "
        "them. Exit 2 on an unreadable or invalid state, configuration or option.",
    )
    parser.add_argument(
        "--state", type=Path, default=None, metavar="STATE.json",
        help="learning state written by `piezo-ilc learn`",
    )
    parser.add_argument(
        "--f-alpha", type=float, default=None, metavar="HZ",
        help="step frequency [Hz] the tables are for (negative: walking backwards); "
        "needed with a state of two or more knots (one knot: its frequency)",
    )
    parser.add_argument(
        "-o", "--output", type=Path, required=True, metavar="LUT.csv",
        help="CSV file to write ('-' = standard output)",
    )
    add_learning_arguments(parser)
    parser.set_defaults(handler=_handle)


def tables_csv(volts: Any, contact: Any, alpha: Any) -> str:
    """CSV text of tables: volts (4, L), contact (2, L), alpha (L,)."""
    lines = [CSV_HEADER]
    for i in range(alpha.shape[0]):
        values = ",".join(repr(float(v)) for v in volts[:, i])
        lines.append(f"{float(alpha[i])!r},{values},{int(contact[0, i])},{int(contact[1, i])}")
    return "\n".join(lines) + "\n"


def _handle(args: argparse.Namespace) -> int:
    from piezo_ilc.service.config_files import SettingsFileError
    from piezo_ilc.service.learning import LearningError, RateAwareLearner

    if args.f_alpha is not None and not (math.isfinite(args.f_alpha) and args.f_alpha != 0.0):
        print(f"tables: --f-alpha must be a finite, non-zero frequency, got {args.f_alpha}",
              file=sys.stderr)
        return EXIT_BAD_INPUT
    try:
        learner = RateAwareLearner(settings_from_args(args).to_rate_aware_config())
        state = learner.initial_state() if args.state is None else load_state(learner, args.state)
        f_alpha: float | None = args.f_alpha
        if f_alpha is None and len(state.knots) == 1:
            # one knot: its tables are the state's only learned ones, so they are meant
            f_alpha = state.knots[0].frequency_hz
        elif f_alpha is None and state.knots:
            listed = ", ".join(f"{k.frequency_hz:g}" for k in state.knots)
            print(f"tables: {args.state} holds tables at {listed} Hz: give --f-alpha HZ",
                  file=sys.stderr)
            return EXIT_BAD_INPUT
        tables = learner.tables_at(state, f_alpha if f_alpha is not None else 1.0)
    except (SettingsFileError, LearningError) as error:
        print(f"tables: {error}", file=sys.stderr)
        return EXIT_BAD_INPUT
    except OSError as error:
        print(f"tables: cannot read {args.state}: {error.strerror or error}", file=sys.stderr)
        return EXIT_BAD_INPUT
    text = tables_csv(tables.volts, tables.contact, tables.alpha)
    if str(args.output) == "-":
        sys.stdout.write(text)
        return 0
    try:
        write_atomically(args.output, text)
    except OSError as error:
        print(f"tables: cannot write {args.output}: {error.strerror or error}", file=sys.stderr)
        return EXIT_BAD_INPUT
    at = "" if f_alpha is None else f" at {f_alpha:g} Hz"
    if args.f_alpha is None and f_alpha is not None:
        at += " (the state's only knot)"
    print(
        f"wrote {tables.length} entries{at} (iteration {state.iteration}, "
        f"{len(state.knots)} knots, CRC32 0x{tables.crc32():08x}) to {args.output}"
    )
    return 0
