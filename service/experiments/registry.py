"""Named experiments: what each one is, and how to run it with the common options."""

from __future__ import annotations

import importlib
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path

from piezo_ilc.service.experiments.errors import UnknownExperiment

DEFAULT_OUT_ROOT = Path("runs/experiments")
DEFAULT_SEED = 0
ACTUATORS = ("default", "stiff-hysteretic")


@dataclass(frozen=True)
class ExperimentOptions:
    """Options shared by every experiment (the CLI flags)."""

    seed: int = DEFAULT_SEED
    out_dir: Path = DEFAULT_OUT_ROOT
    actuators: tuple[str, ...] = ()  # empty: the experiment's own default


@dataclass(frozen=True)
class ExperimentResult:
    """Files an experiment wrote and a printable summary of its figures."""

    name: str
    seed: int
    csv_paths: list[Path] = field(default_factory=list)
    png_paths: list[Path] = field(default_factory=list)
    summary: str = ""


Runner = Callable[[ExperimentOptions], ExperimentResult]


@dataclass(frozen=True)
class ExperimentSpec:
    name: str
    summary: str
    module: str  # module defining ``run(options) -> ExperimentResult``

    def runner(self) -> Runner:
        """The experiment's ``run`` function (its module is imported on first use)."""
        run: Runner = importlib.import_module(self.module).run
        return run


EXPERIMENTS: dict[str, ExperimentSpec] = {
    spec.name: spec
    for spec in (
        ExperimentSpec(
            "fig7", "trendline deviation at 1, π, 2√6, 8 Hz in time and in α",
            "piezo_ilc.service.experiments.fig7",
        ),
        ExperimentSpec(
            "fig10", "20 trials over 1, 10, 21, 17 Hz, M = 100 + slope: RMS(e), RMS(e_td), "
            "error versus α at trials 0, 5, 9, 10, 15 (Fig. 11)",
            "piezo_ilc.service.experiments.fig10",
        ),
        ExperimentSpec(
            "fig12", "learned shear waveforms at trial 20 against the nominal ones",
            "piezo_ilc.service.experiments.fig12",
        ),
        ExperimentSpec(
            "fig13", "1, 5, 8, 3 Hz with hysteresis: learning with and without a hysteresis "
            "feed-forward", "piezo_ilc.service.experiments.fig13",
        ),
        ExperimentSpec(
            "compare", "five methods side by side, both actuators, constant and varying f_α",
            "piezo_ilc.service.experiments.compare",
        ),
        ExperimentSpec(
            "robustness", "gain errors of ĉ (γ·c = 2.5 … 0.5) with the divergence guard, and "
            "M = 10, 50, 100, 200", "piezo_ilc.service.experiments.robustness",
        ),
    )
}


def get_experiment(name: str) -> ExperimentSpec:
    """The experiment registered as ``name``; raises ``UnknownExperiment`` otherwise."""
    try:
        return EXPERIMENTS[name]
    except KeyError as error:
        raise UnknownExperiment(name, sorted(EXPERIMENTS)) from error


def run_experiment(name: str, options: ExperimentOptions) -> ExperimentResult:
    """Run the named experiment; its files go to ``options.out_dir / name``."""
    spec = get_experiment(name)
    return spec.runner()(options)
