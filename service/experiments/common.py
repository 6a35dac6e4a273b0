"""Pieces shared by the named experiments: options and results, schedules, output files,
plot style."""

from __future__ import annotations

import math
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import TYPE_CHECKING, Any

from piezo_ilc.service.experiments.trial import FAlpha

if TYPE_CHECKING:
    from matplotlib.figure import Figure

DEFAULT_OUT_ROOT = Path("runs/experiments")
DEFAULT_SEED = 0
ACTUATORS = ("default", "stiff-hysteretic")
Progress = Callable[[str], None]  # receives one line of progress text


@dataclass(frozen=True)
class ExperimentOptions:
    """Options shared by every experiment (the CLI flags).

    ``progress`` receives a line of text whenever a part of a long experiment is done
    (None: silent).
    """

    seed: int = DEFAULT_SEED
    out_dir: Path = DEFAULT_OUT_ROOT
    actuators: tuple[str, ...] = ()  # empty: the experiment's own default
    progress: Progress | None = None

    def report(self, line: str) -> None:
        """Pass a line of progress on, if anyone listens."""
        if self.progress is not None:
            self.progress(line)


@dataclass(frozen=True)
class ExperimentResult:
    """Files an experiment wrote and a printable summary of its figures."""

    name: str
    seed: int
    csv_paths: list[Path] = field(default_factory=list)
    png_paths: list[Path] = field(default_factory=list)
    summary: str = ""

TRIAL_COUNT = 21  # trials 0…20: "after 20 trials" is the error measured in trial 20
BLOCK_LENGTH = 5  # trials per step frequency in the cycling schedules (paper Figs. 10, 13)
FIG10_FREQUENCIES_HZ = (1.0, 10.0, 21.0, 17.0)
FIG13_FREQUENCIES_HZ = (1.0, 5.0, 8.0, 3.0)
CONSTANT_FREQUENCY_HZ = 10.0
# 1.5 s at 10 kHz: N = 15 000 samples, and 1.5 cycles at the slowest 1 Hz, so every trial
# covers the whole α range (the method's assumption) with a margin.
TRIAL_DURATION_S = 1.5
REPORT_AFTER = (1, 3, 10, 20)  # trials after which RMS(e_td) is reported
CONVERGED_MULTIPLE = 1.5  # "converged": RMS(e_td) within 1.5 × the noise floor


def cycling_schedule(
    frequencies_hz: Sequence[float], trial_count: int = TRIAL_COUNT, block: int = BLOCK_LENGTH
) -> list[FAlpha]:
    """f_α of trial j: ``frequencies_hz[(j // block) % len(frequencies_hz)]``."""
    return [frequencies_hz[(j // block) % len(frequencies_hz)] for j in range(trial_count)]


def constant_schedule(
    frequency_hz: float = CONSTANT_FREQUENCY_HZ, trial_count: int = TRIAL_COUNT
) -> list[FAlpha]:
    return [frequency_hz] * trial_count


def output_dir(out_dir: Path) -> Path:
    out_dir.mkdir(parents=True, exist_ok=True)
    return out_dir


def new_figure(rows: int, columns: int, width: float, height: float) -> tuple[Figure, Any]:
    """A figure on the non-interactive backend (no display needed)."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    figure, axes = plt.subplots(rows, columns, figsize=(width, height), squeeze=False)
    return figure, axes


def save_figure(figure: Figure, path: Path) -> Path:
    import matplotlib.pyplot as plt

    path.parent.mkdir(parents=True, exist_ok=True)
    figure.tight_layout()
    figure.savefig(path, dpi=110)
    plt.close(figure)
    return path


def format_ratio(value: float | None) -> str:
    """A floor multiple for a table: ``3.2``, ``1.05``, ``—`` when absent, ``∞`` if not finite."""
    if value is None:
        return "—"
    if not math.isfinite(value):
        return "∞"
    if value >= 100.0:
        return f"{value:.0f}"
    return f"{value:.3g}"
