"""Physics-based walking piezo stepper: actuator descriptions, plant, trial runner.

Pure numpy/scipy; the only I/O is reading actuator TOML files. The analysis of what a
trial measured (tracking error, trendline deviation, noise floor, the α-reproducibility
experiment) lives with the learning core's single definitions, in
``piezo_ilc.service.experiments.analysis``.
"""

from piezo_ilc.sim_bus.plant.errors import ActuatorConfigError, PlantError, PlantInputError
from piezo_ilc.sim_bus.plant.params import ActuatorParams, builtin_actuators, load_actuator
from piezo_ilc.sim_bus.plant.plant import PlantChunk, StepperPlant
from piezo_ilc.sim_bus.plant.reference import reference_tables
from piezo_ilc.sim_bus.plant.trial import TrialRecord, run_trial

__all__ = [
    "ActuatorConfigError",
    "ActuatorParams",
    "PlantChunk",
    "PlantError",
    "PlantInputError",
    "StepperPlant",
    "TrialRecord",
    "builtin_actuators",
    "load_actuator",
    "reference_tables",
    "run_trial",
]
