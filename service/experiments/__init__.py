"""Named offline experiments: the paper's figures reproduced, and the method against its
alternatives, on the simulated actuator with the learning core (no bus, no asyncio).

``piezo-ilc experiment NAME`` runs one; see docs/experiments.md. Public API:
``registry.run_experiment(name, ExperimentOptions(...))``, the methods of
``service.experiments.methods`` behind ``CompensationMethod``, ``runner.run_campaign`` /
``run_side_by_side`` on any ``runner.TrialSimulator``, ``simulator.PlantSimulator``, and
``analysis`` (noise floor, α-reproducibility) on the learning core's error definitions.
"""

from piezo_ilc.service.experiments.errors import (
    ExperimentError,
    MethodConfigError,
    TrialDataError,
    UnknownExperiment,
)
from piezo_ilc.service.experiments.registry import (
    EXPERIMENTS,
    ExperimentOptions,
    ExperimentResult,
    get_experiment,
    run_experiment,
)

__all__ = [
    "EXPERIMENTS",
    "ExperimentError",
    "ExperimentOptions",
    "ExperimentResult",
    "MethodConfigError",
    "TrialDataError",
    "UnknownExperiment",
    "get_experiment",
    "run_experiment",
]
