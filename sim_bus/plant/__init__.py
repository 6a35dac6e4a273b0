"""Physics-based walking piezo stepper: actuator descriptions, plant, trial runner.

Pure numpy/scipy; the only I/O is reading actuator TOML files.
"""

from piezo_ilc.sim_bus.plant.analysis import (
    FIG7_FREQUENCIES_HZ,
    AlphaReproducibility,
    alpha_reproducibility,
    harmonic_energy_fraction,
    noise_floor,
    trend_deviation,
)
from piezo_ilc.sim_bus.plant.errors import ActuatorConfigError, PlantError, PlantInputError
from piezo_ilc.sim_bus.plant.params import ActuatorParams, builtin_actuators, load_actuator
from piezo_ilc.sim_bus.plant.plant import PlantChunk, StepperPlant
from piezo_ilc.sim_bus.plant.reference import reference_tables
from piezo_ilc.sim_bus.plant.trial import TrialRecord, run_trial

__all__ = [
    "FIG7_FREQUENCIES_HZ",
    "ActuatorConfigError",
    "ActuatorParams",
    "AlphaReproducibility",
    "PlantChunk",
    "PlantError",
    "PlantInputError",
    "StepperPlant",
    "TrialRecord",
    "alpha_reproducibility",
    "builtin_actuators",
    "harmonic_energy_fraction",
    "load_actuator",
    "noise_floor",
    "reference_tables",
    "run_trial",
    "trend_deviation",
]
