"""A pure-gain walking plant with an α-periodic disturbance, for the baseline tests.

Position is ``κ_true·α + d(α) + c·(v(t) − v(0)) + noise``, where ``v`` is the common-mode
deviation of the shear voltages from the synthetic nominal shears: exactly the static-gain
plant of the method page, with nothing borrowed from the real simulator.
"""

from __future__ import annotations

import numpy as np

from piezo_ilc.drivers.protocol.tables import sample_tables
from piezo_ilc.service.experiments.analysis import NoiseFloor, rms
from piezo_ilc.service.experiments.trial import (
    Command,
    FAlpha,
    FloatArray,
    TrialData,
    alpha_of_time,
    mean_frequency,
)
from piezo_ilc.service.learning import tracking_error, trend_deviation

STEP_SIZE = 3e-7
SHEAR_GAIN = 3e-9
TABLE_LENGTH = 256


def disturbance(alpha: FloatArray) -> FloatArray:
    """α-periodic disturbance [m]: a few harmonics and a narrow bump."""
    wrapped = np.mod(alpha, 2 * np.pi)
    bump = 4e-9 * np.exp(-(((wrapped - 2.0) / 0.05) ** 2))
    return 2e-8 * np.sin(3 * alpha) + 1e-8 * np.cos(7 * alpha + 0.3) + bump


def nominal_tables() -> FloatArray:
    """(4, L) tables: clamps alternate, shears ramp up in contact and retract when lifted."""
    angles = 2 * np.pi * np.arange(TABLE_LENGTH) / TABLE_LENGTH
    tables = np.zeros((4, TABLE_LENGTH))
    tables[0] = np.where(angles < np.pi, 200.0, -200.0)
    tables[1] = -tables[0]
    tables[2] = 100.0 * np.sin(angles)
    tables[3] = -tables[2]
    return tables


class SyntheticPlant:
    """Implements the runner's ``TrialSimulator`` protocol."""

    sample_rate_hz = 10_000.0

    def __init__(self, noise_m: float = 1e-9, slope_mismatch: float = 0.02) -> None:
        self.noise_m = noise_m
        self.slope_mismatch = slope_mismatch
        self.nominal = nominal_tables()

    @property
    def step_size(self) -> float:
        return STEP_SIZE

    def _axes(self, f_alpha: FAlpha, duration_s: float) -> tuple[FloatArray, FloatArray]:
        t = np.arange(round(duration_s * self.sample_rate_hz)) / self.sample_rate_hz
        return t, alpha_of_time(f_alpha, t)

    def _noise(self, seed: int, n: int) -> FloatArray:
        return np.random.default_rng(seed).normal(0.0, self.noise_m, n)

    def run(self, command: Command, f_alpha: FAlpha, duration_s: float, seed: int) -> TrialData:
        t, alpha = self._axes(f_alpha, duration_s)
        volts = sample_tables(command.tables_volts, alpha)
        if command.shear_offset_volts is not None:
            volts[2:] += command.shear_offset_volts[np.newaxis, :]
        volts = np.clip(volts, -250.0, 250.0)
        deviation = (volts[2:] - sample_tables(self.nominal, alpha)[2:]).mean(axis=0)
        position = (
            STEP_SIZE * (1 + self.slope_mismatch) * alpha
            + disturbance(alpha)
            + SHEAR_GAIN * (deviation - deviation[0])
            + self._noise(seed, t.size)
        )
        return TrialData(t, alpha, position, mean_frequency(f_alpha, duration_s))

    def noise_floors(self, f_alpha: FAlpha, duration_s: float, seed: int) -> NoiseFloor:
        t, alpha = self._axes(f_alpha, duration_s)
        error = tracking_error(alpha, STEP_SIZE * alpha - self._noise(seed, t.size), STEP_SIZE)
        return NoiseFloor(rms(trend_deviation(alpha, error)), rms(error))
