"""Plants for the simulated board: the physics plant of ``sim_bus.plant`` for an actuator,
or a minimal plant that follows the tables.

The minimal plant (TableFollowingPlant): the mover moves with the shear of the group in
contact (clamp at or above the contact threshold): Δx = ĉ·Δs, averaged over the groups
in contact during a takeover. No hysteresis, creep or noise; enough to show that
positions follow the uploaded tables.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass
from typing import Any

import numpy as np
import numpy.typing as npt

from piezo_ilc.drivers.protocol.constants import METRES_PER_COUNT
from piezo_ilc.sim_bus.plant import ActuatorParams, StepperPlant, load_actuator

DEFAULT_SHEAR_GAIN_M_PER_V = 3e-9
DEFAULT_CONTACT_THRESHOLD_V = 0.0
PlantFactory = Callable[[int], Any]


def physics_plant_factory(params: ActuatorParams | None) -> PlantFactory:
    """Seed -> StepperPlant of ``params`` (the shipped default actuator when None)."""
    actuator = params if params is not None else load_actuator("default")
    return lambda seed: StepperPlant(actuator, seed)



@dataclass(frozen=True)
class PlantOutput:
    position_true: npt.NDArray[np.float64]
    encoder_counts: npt.NDArray[np.int64]


class TableFollowingPlant:
    """Stateful ideal walker: ``step(volts (4, n))`` -> positions and encoder counts."""

    def __init__(self, shear_gain_m_per_v: float = DEFAULT_SHEAR_GAIN_M_PER_V,
                 contact_threshold_v: float = DEFAULT_CONTACT_THRESHOLD_V) -> None:
        self.shear_gain_m_per_v = shear_gain_m_per_v
        self.contact_threshold_v = contact_threshold_v
        self._position = 0.0
        self._last_shear: npt.NDArray[np.float64] | None = None

    def step(self, volts: npt.NDArray[np.float64]) -> PlantOutput:
        volts = np.asarray(volts, dtype=np.float64)
        shear = volts[2:4]
        previous = shear[:, :1] if self._last_shear is None else self._last_shear
        delta = np.diff(shear, axis=1, prepend=previous)
        contact = volts[0:2] >= self.contact_threshold_v
        in_contact = contact.sum(axis=0)
        moved = np.where(contact, delta, 0.0).sum(axis=0)
        step = np.divide(moved, in_contact, out=np.zeros_like(moved), where=in_contact > 0)
        position = self._position + np.cumsum(step * self.shear_gain_m_per_v)
        if position.size:
            self._position = float(position[-1])
            self._last_shear = shear[:, -1:].copy()
        counts = np.floor(position / METRES_PER_COUNT).astype(np.int64)
        return PlantOutput(position, counts)
