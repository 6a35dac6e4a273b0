"""A plain reference set of walking waveforms, so the plant package can run on its own.

The project's waveform designer is ``service.learning.nominal_tables`` (which the plant
must not import). This is an independent, deliberately simple construction following
the same conventions (docs/architecture.md): channels c1 c2 s1 s2; group 1 in contact on
[−T, π], group 2 on [π − T, 2π]; each shear linear with slope κ/ĉ over its contact window
(widened by a guard) and a cosine retraction while lifted; clamps swing between the
lifted and the clamped level with a sine edge centred on the window boundary, so contact
(clamp ≥ threshold) holds exactly on the window. With c = ĉ and no disturbance the mover
follows κ·α. :func:`noise_floor` uses it when no tables are given.
"""

from __future__ import annotations

import math

import numpy as np
import numpy.typing as npt

from piezo_ilc.sim_bus.plant.errors import PlantInputError
from piezo_ilc.sim_bus.plant.params import ActuatorParams

FloatArray = npt.NDArray[np.float64]
TWO_PI = 2.0 * math.pi

TAKEOVER_FRACTION = 0.05  # each takeover: 5 % of a cycle
CLAMP_EDGE_FRACTION = 0.04  # one clamp swing: 4 % of a cycle
SHEAR_GUARD_FRACTION = 0.01  # shear stays linear 1 % of a cycle beyond its window
CLAMP_CLAMPED_V = 200.0
CLAMP_LIFTED_V = -200.0


def reference_tables(params: ActuatorParams, table_length: int = 1024) -> FloatArray:
    """Reference walking tables (4, table_length) [V] for ``params``' κ, ĉ and threshold."""
    if table_length < 64:
        raise PlantInputError(f"table_length must be >= 64, got {table_length}")
    alpha = TWO_PI * np.arange(table_length) / table_length
    takeover = TWO_PI * TAKEOVER_FRACTION
    edge = TWO_PI * CLAMP_EDGE_FRACTION
    guard = TWO_PI * SHEAR_GUARD_FRACTION
    slope = params.step_size_m_per_rad / params.nominal_shear_gain_m_per_v  # V/rad
    half_linear = 0.5 * (math.pi + takeover) + guard
    tables = np.empty((4, table_length))
    for group in (0, 1):
        window_start = -takeover + math.pi * group
        centre = window_start + 0.5 * (math.pi + takeover)
        local = np.mod(alpha - centre + math.pi, TWO_PI) - math.pi  # in [−π, π)
        inside = 0.5 * (math.pi + takeover) - np.abs(local)  # distance into the window
        ramp = np.clip(inside / (0.5 * edge), -1.0, 1.0)
        high = CLAMP_CLAMPED_V - params.contact_threshold_v
        low = params.contact_threshold_v - CLAMP_LIFTED_V
        clamp = np.where(ramp >= 0.0, high, low) * np.sin(0.5 * math.pi * ramp)
        tables[group] = params.contact_threshold_v + clamp
        linear = np.abs(local) <= half_linear
        beyond = np.mod(local - half_linear, TWO_PI)  # 0 … 2π − 2h across the retraction
        retraction = half_linear * np.cos(math.pi * beyond / (TWO_PI - 2.0 * half_linear))
        tables[2 + group] = slope * np.where(linear, local, retraction)
    peak = float(np.max(np.abs(tables)))
    if peak > min(abs(params.voltage_min), params.voltage_max):
        raise PlantInputError(
            f"reference tables need ±{peak:.1f} V, beyond the actuator's range"
        )
    return tables
