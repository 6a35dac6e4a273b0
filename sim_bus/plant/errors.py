"""Exception hierarchy of the plant package (one root, builtins subclassed where apt)."""

from __future__ import annotations


class PlantError(Exception):
    """Root of every error raised by :mod:`sim_bus.plant`."""


class ActuatorConfigError(PlantError, ValueError):
    """An actuator description (TOML or keyword values) is malformed or out of range."""


class PlantInputError(PlantError, ValueError):
    """Input handed to the plant or the trial runner is malformed (shape, NaN, range)."""
