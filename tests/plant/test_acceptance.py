"""The plant against the project's nominal waveforms: with every disturbance off, the
mechanics follow κα exactly, so the waveform design and the plant agree on the shared
conventions. (What the disturbances amount to is measured in
``tests/experiments/test_plant_analysis.py``, with the learning core's error definitions.)
"""

from __future__ import annotations

import math

import numpy as np
import pytest

from piezo_ilc.service.learning import WaveformDesign, nominal_tables
from piezo_ilc.sim_bus.plant import load_actuator, run_trial

ACTUATORS = ["default", "stiff-hysteretic"]


@pytest.mark.parametrize("name", ACTUATORS)
def test_without_disturbances_the_mover_follows_kappa_alpha(name: str) -> None:
    params = load_actuator(name).ideal()
    nominal = nominal_tables(WaveformDesign(), 1024).volts
    kappa = params.step_size_m_per_rad

    def profile(t: np.ndarray) -> np.ndarray:
        return 1.0 + 20.0 * t  # a ramp through the whole 1–21 Hz range

    for f_alpha in (1.0, 2.0 * math.sqrt(6.0), 21.0, -5.0, profile):  # -5: walking back
        record = run_trial(params, nominal, f_alpha, 1.0)
        desired = kappa * (record.alpha - record.alpha[0])
        true = record.position_true - record.position_true[0]
        measured = record.position_measured - record.position_measured[0]
        assert np.max(np.abs(true - desired)) < 1e-15
        assert np.max(np.abs(measured - desired)) <= params.metres_per_count * (1 + 1e-9)
