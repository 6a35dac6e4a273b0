"""Named experiments: what each one is, and how to run it with the common options."""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass

from piezo_ilc.service.experiments import (
    compare,
    fig7,
    fig10,
    fig12,
    fig13,
    rate,
    robustness,
)
from piezo_ilc.service.experiments.common import (
    ACTUATORS,
    DEFAULT_OUT_ROOT,
    DEFAULT_SEED,
    ExperimentOptions,
    ExperimentResult,
)
from piezo_ilc.service.experiments.errors import UnknownExperiment

__all__ = [
    "ACTUATORS",
    "DEFAULT_OUT_ROOT",
    "DEFAULT_SEED",
    "EXPERIMENTS",
    "ExperimentOptions",
    "ExperimentResult",
    "ExperimentSpec",
    "get_experiment",
    "run_experiment",
]

Runner = Callable[[ExperimentOptions], ExperimentResult]


@dataclass(frozen=True)
class ExperimentSpec:
    name: str
    summary: str
    run: Runner


EXPERIMENTS: dict[str, ExperimentSpec] = {
    spec.name: spec
    for spec in (
        ExperimentSpec(
            "fig7", "trendline deviation at 1, π, 2√6, 8 Hz in time and in α", fig7.run,
        ),
        ExperimentSpec(
            "fig10", "20 trials over 1, 10, 21, 17 Hz, M = 100 + slope: RMS(e), RMS(e_td), "
            "error versus α at trials 0, 5, 9, 10, 15 (Fig. 11)", fig10.run,
        ),
        ExperimentSpec(
            "fig12", "learned shear waveforms at trial 20 against the nominal ones", fig12.run,
        ),
        ExperimentSpec(
            "fig13", "1, 5, 8, 3 Hz with hysteresis: learning with and without a hysteresis "
            "feed-forward", fig13.run,
        ),
        ExperimentSpec(
            "rate", "one table against the rate-aware model: RMS(e), RMS(e_td) over 1-21 Hz "
            "after the 1, 10, 21, 17 Hz campaign, learned and unvisited frequencies, a ramp",
            rate.run,
        ),
        ExperimentSpec(
            "compare", "the methods side by side, both actuators, constant and varying f_α",
            compare.run,
        ),
        ExperimentSpec(
            "robustness", "gain errors of ĉ (γ·c = 2.5 … 0.5) with the divergence guard, and "
            "M = 10, 50, 100, 200", robustness.run,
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
    """Run the named experiment; its files go to ``options.out_dir``."""
    return get_experiment(name).run(options)
