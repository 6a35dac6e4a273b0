"""Run compensation methods trial after trial on a simulator and collect per-trial figures.

Side by side means: same simulator, same f_α schedule, same trial seeds (so the same
noise realisation in trial j for every method), same noise floors.
"""

from __future__ import annotations

import csv
import math
import time
from collections.abc import Callable, Iterable, Mapping, Sequence
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Protocol

import numpy as np

from piezo_ilc.service.experiments.analysis import NoiseFloor
from piezo_ilc.service.experiments.errors import ExperimentError, TrialDataError
from piezo_ilc.service.experiments.methods import CompensationMethod
from piezo_ilc.service.experiments.trial import (
    Command,
    FAlpha,
    FloatArray,
    TrialData,
    mean_frequency,
)
from piezo_ilc.service.learning import tracking_error, trend_deviation

Progress = Callable[[str], None]  # receives one line of progress text

SEED_STRIDE = 1000  # trial j of base seed s runs with seed s·1000 + j: distinct, printable


class TrialSimulator(Protocol):
    """What the runner needs from a plant: whole trials and the noise floor."""

    @property
    def step_size(self) -> float:
        """κ of the reference κ·α [m/rad]."""
        ...

    @property
    def sample_rate_hz(self) -> float: ...

    def run(self, command: Command, f_alpha: FAlpha, duration_s: float, seed: int) -> TrialData:
        """Run one whole trial from the same initial position."""
        ...

    def noise_floors(self, f_alpha: FAlpha, duration_s: float, seed: int) -> NoiseFloor:
        """RMS(e_td) and RMS(e) [m] of the measurement alone for this trial."""
        ...


def trial_seed(seed: int, trial: int) -> int:
    """Seed of trial ``trial`` in a campaign with base seed ``seed``."""
    return seed * SEED_STRIDE + trial


def rms(values: FloatArray) -> float:
    return float(np.sqrt(np.mean(np.square(values))))


@dataclass(frozen=True)
class TrialFigures:
    """Per-trial figures of one method (one CSV row)."""

    method: str
    trial: int
    seed: int
    f_alpha_hz: float
    sample_count: int
    rms_error: float
    rms_trend_deviation: float
    noise_floor: float
    error_floor: float

    @property
    def floor_ratio(self) -> float:
        """RMS(e_td) as a multiple of its noise floor."""
        return self.rms_trend_deviation / self.noise_floor

    @property
    def error_floor_ratio(self) -> float:
        """RMS(e) as a multiple of its noise floor."""
        return self.rms_error / self.error_floor


@dataclass(frozen=True)
class TrialSnapshot:
    """Everything about one kept trial, for plots (error versus α, tables)."""

    alpha: FloatArray
    error: FloatArray
    trend_deviation: FloatArray
    tables_volts: FloatArray


@dataclass
class Campaign:
    """All trials of one method."""

    method: str
    figures: list[TrialFigures] = field(default_factory=list)
    snapshots: dict[int, TrialSnapshot] = field(default_factory=dict)
    next_tables_volts: FloatArray | None = None

    def series(self, attribute: str) -> FloatArray:
        """One figure over the trials, e.g. ``series("rms_trend_deviation")``."""
        return np.array([float(getattr(f, attribute)) for f in self.figures])

    def floor_ratios(self) -> FloatArray:
        return np.array([f.floor_ratio for f in self.figures])

    def trials_to_reach(self, floor_multiple: float) -> int | None:
        """First trial index whose RMS(e_td) is within ``floor_multiple`` × floor, or None."""
        for figures in self.figures:
            if figures.floor_ratio <= floor_multiple:
                return figures.trial
        return None


class NoiseFloors:
    """Noise floors per trial, computed once and shared by every method."""

    def __init__(self, simulator: TrialSimulator) -> None:
        self._simulator = simulator
        self._cache: dict[tuple[int, float, float | int], NoiseFloor] = {}

    def get(self, f_alpha: FAlpha, duration_s: float, seed: int) -> NoiseFloor:
        profile = id(f_alpha) if callable(f_alpha) else float(f_alpha)
        key = (seed, duration_s, profile)
        if key not in self._cache:
            floor = self._simulator.noise_floors(f_alpha, duration_s, seed)
            for value in (floor.trend_deviation, floor.error):
                if not (math.isfinite(value) and value > 0.0):
                    raise TrialDataError(f"noise floor must be finite and > 0, got {value}")
            self._cache[key] = floor
        return self._cache[key]


def evaluate(
    command: Command,
    simulator: TrialSimulator,
    f_alpha: FAlpha,
    duration_s: float,
    seed: int,
    floors: NoiseFloors,
    method: str = "",
    trial: int = 0,
) -> tuple[TrialFigures, TrialData]:
    """Run one trial of a command (nothing learned) and its figures."""
    data = simulator.run(command, f_alpha, duration_s, seed)
    error = tracking_error(data.alpha, data.position, simulator.step_size)
    floor = floors.get(f_alpha, duration_s, seed)
    figures = TrialFigures(
        method=method,
        trial=trial,
        seed=seed,
        f_alpha_hz=mean_frequency(f_alpha, duration_s),
        sample_count=data.sample_count,
        rms_error=rms(error),
        rms_trend_deviation=rms(trend_deviation(data.alpha, error)),
        noise_floor=floor.trend_deviation,
        error_floor=floor.error,
    )
    return figures, data


def run_campaign(
    method: CompensationMethod,
    simulator: TrialSimulator,
    schedule: Sequence[FAlpha],
    duration_s: float,
    seed: int,
    keep_trials: Iterable[int] = (),
    floors: NoiseFloors | None = None,
    label: str | None = None,
    progress: Progress | None = None,
) -> Campaign:
    """Run ``len(schedule)`` trials of one method, learning after each.

    Parameters
    ----------
    method : the compensation method (its state advances).
    simulator : the plant.
    schedule : f_α of trial j (a constant [Hz] or a profile t → Hz).
    duration_s : length of every trial [s] (time-equidistant samples, same count).
    seed : base seed; trial j uses ``trial_seed(seed, j)``.
    keep_trials : trial indices whose error and tables are kept for plots.
    floors : shared noise floors (a fresh cache when None).
    label : name of the campaign in figures and CSV rows (default: the method's name).
    progress : called with a line of text when the campaign is done.
    """
    floors = floors or NoiseFloors(simulator)
    keep = set(keep_trials)
    campaign = Campaign(label or method.name)
    sample_count = round(duration_s * simulator.sample_rate_hz)
    started = time.monotonic()
    for trial_index, f_alpha in enumerate(schedule):
        seed_j = trial_seed(seed, trial_index)
        command = method.command(sample_count)
        figures, trial = evaluate(
            command, simulator, f_alpha, duration_s, seed_j, floors, campaign.method,
            trial_index,
        )
        campaign.figures.append(figures)
        if trial_index in keep:
            error = tracking_error(trial.alpha, trial.position, simulator.step_size)
            campaign.snapshots[trial_index] = TrialSnapshot(
                trial.alpha, error, trend_deviation(trial.alpha, error),
                command.tables_volts.copy(),
            )
        try:
            method.learn(trial)
        except ExperimentError:
            raise
        except ValueError as error:  # LearningError and friends: say which trial and method
            raise TrialDataError(
                f"{campaign.method} could not learn from trial {trial_index}: {error}"
            ) from error
    campaign.next_tables_volts = method.command(sample_count).tables_volts.copy()
    if progress is not None and campaign.figures:
        last = campaign.figures[-1]
        progress(
            f"{campaign.method}: {len(campaign.figures)} trials in "
            f"{time.monotonic() - started:.1f} s, last RMS(e_td) {last.floor_ratio:.3g}x "
            f"and RMS(e) {last.error_floor_ratio:.3g}x the floor"
        )
    return campaign


def run_side_by_side(
    methods: Sequence[CompensationMethod],
    simulator: TrialSimulator,
    schedule: Sequence[FAlpha],
    duration_s: float,
    seed: int,
    keep_trials: Iterable[int] = (),
    progress: Progress | None = None,
) -> list[Campaign]:
    """Run every method on the same trials (same seeds, same schedule, same floors)."""
    floors = NoiseFloors(simulator)
    keep = tuple(keep_trials)
    return [
        run_campaign(method, simulator, schedule, duration_s, seed, keep, floors, None, progress)
        for method in methods
    ]


def figures_rows(
    campaigns: Iterable[Campaign], context: Mapping[str, object] | None = None
) -> list[dict[str, object]]:
    """CSV rows: the context columns, then every field of ``TrialFigures`` and the ratio."""
    rows: list[dict[str, object]] = []
    for campaign in campaigns:
        for figures in campaign.figures:
            row: dict[str, object] = dict(context or {})
            row.update(asdict(figures))
            row["floor_ratio"] = figures.floor_ratio
            row["error_floor_ratio"] = figures.error_floor_ratio
            rows.append(row)
    return rows


def write_csv(path: Path, rows: Sequence[Mapping[str, object]]) -> Path:
    """Write rows (same keys, in order of the first row) to ``path``; returns the path."""
    if not rows:
        raise TrialDataError(f"no rows to write to {path}")
    path.parent.mkdir(parents=True, exist_ok=True)
    with path.open("w", newline="") as handle:
        writer = csv.DictWriter(handle, fieldnames=list(rows[0].keys()))
        writer.writeheader()
        for row in rows:
            writer.writerow(
                {k: (f"{v:.6g}" if isinstance(v, float) else v) for k, v in row.items()}
            )
    return path
