"""`piezo-ilc tables`: write the current waveform tables (nominal or learned) as CSV.

Also holds the learning options shared with `piezo-ilc learn` (``--config`` + overrides).
"""

from __future__ import annotations

import argparse
import os
import sys
import tempfile
from pathlib import Path
from typing import TYPE_CHECKING, Any

if TYPE_CHECKING:
    from piezo_ilc.service.learning import Learner, LearningState
    from piezo_ilc.service.learning_config import LearningSettings

CSV_HEADER = "alpha_rad,c1_V,c2_V,s1_V,s2_V,contact1,contact2"

# command-line option -> LearningSettings field, with type and help
_OVERRIDES: tuple[tuple[str, str, type, str], ...] = (
    ("--step-size", "step_size", float, "kappa [m/rad]"),
    ("--shear-gain", "shear_gain", float, "c_hat [m/V]"),
    ("--learning-gain", "learning_gain", float, "gamma [V/m] (0 < gamma·c_hat < 2)"),
    ("--gain-ratio", "gain_ratio", float, "gamma·c_hat, used when --learning-gain is unset"),
    ("--harmonics", "harmonics", int, "Fourier harmonics M (0 = none)"),
    ("--table-length", "table_length", int, "table entries L (power of two, 256…4096)"),
    ("--voltage-max", "voltage_max", float, "symmetric voltage range [V]"),
    ("--rbf-count", "rbf_count", int, "periodic radial basis functions (0 = none)"),
    ("--rbf-width", "rbf_width", float, "RBF width [rad] (0 = half the spacing)"),
    ("--forgetting", "forgetting", float, "forgetting factor q in (0, 1], every parameter"),
    (
        "--forgetting-cutoff",
        "forgetting_cutoff_harmonic",
        int,
        "harmonic i_c above which q rolls off as q·(i_c/i)^2",
    ),
)


def add_learning_arguments(parser: argparse.ArgumentParser) -> None:
    """``--config FILE`` (TOML with a [learning] table) and per-parameter overrides."""
    parser.add_argument(
        "--config",
        type=Path,
        default=None,
        metavar="FILE",
        help="TOML file whose [learning] table holds the learning parameters",
    )
    group = parser.add_argument_group("overrides of the configuration")
    for option, field, kind, text in _OVERRIDES:
        group.add_argument(option, dest=f"set_{field}", type=kind, default=None, help=text)


def settings_from_args(args: argparse.Namespace) -> LearningSettings:
    """LearningSettings from ``--config`` and overrides (SettingsFileError on bad input)."""
    from piezo_ilc.service.learning_config import load_learning_settings

    overrides: dict[str, Any] = {
        field: getattr(args, f"set_{field}") for _, field, _, _ in _OVERRIDES
    }
    return load_learning_settings(args.config, overrides)


def load_state(learner: Learner, path: Path) -> LearningState:
    """The state stored at ``path``, validated against the learner's configuration."""
    from piezo_ilc.service.learning import LearningState

    return LearningState.from_json(path.read_text(encoding="utf-8"), learner.config)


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
        help="write the waveform tables (nominal, or of a learning state) as CSV",
        description="Write the waveform lookup tables as CSV with the header "
        f"{CSV_HEADER}, one row per entry, alpha_i = 2*pi*i/L. Without --state the "
        "nominal tables of the configuration are written.",
    )
    parser.add_argument("--state", type=Path, default=None, help="learning state JSON")
    parser.add_argument(
        "-o", "--output", type=Path, required=True, help="CSV file to write ('-' = stdout)"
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
    from piezo_ilc.service.learning import Learner, LearningError

    try:
        learner = Learner(settings_from_args(args).to_learning_config())
        state = learner.initial_state() if args.state is None else load_state(learner, args.state)
        tables = learner.tables(state)
    except (SettingsFileError, LearningError) as error:
        print(f"tables: {error}", file=sys.stderr)
        return 2
    except OSError as error:
        print(f"tables: cannot read {args.state}: {error.strerror or error}", file=sys.stderr)
        return 2
    text = tables_csv(tables.volts, tables.contact, tables.alpha)
    if str(args.output) == "-":
        sys.stdout.write(text)
    else:
        try:
            write_atomically(args.output, text)
        except OSError as error:
            print(f"tables: cannot write {args.output}: {error}", file=sys.stderr)
            return 2
        print(
            f"wrote {tables.length} entries (iteration {state.iteration}, "
            f"CRC32 0x{tables.crc32():08x}) to {args.output}"
        )
    return 0
