"""The runner's view of the simulated actuator (``sim_bus.plant``): whole trials, no bus.

Every method's trial goes through the same path: tables sampled at α(t) (periodic linear
interpolation, as the board does), plus the time-domain method's per-sample shear offset
when there is one, into a fresh ``StepperPlant`` seeded for the trial, so every trial
starts at the same position and trial j has the same noise for every method.
"""

from __future__ import annotations

from pathlib import Path
from typing import TYPE_CHECKING

import numpy as np

from piezo_ilc.drivers.protocol.tables import sample_tables
from piezo_ilc.service.experiments.common import require
from piezo_ilc.service.experiments.errors import TrialDataError
from piezo_ilc.service.experiments.trial import (
    SHEAR_CHANNELS,
    Command,
    FAlpha,
    FloatArray,
    TrialData,
    mean_frequency,
)

if TYPE_CHECKING:
    from piezo_ilc.service.learning import WaveformDesign
    from piezo_ilc.sim_bus.plant import ActuatorParams

TABLE_LENGTH = 1024


def design_for(params: ActuatorParams) -> WaveformDesign:
    """The waveform design matching an actuator's design values (κ, ĉ, range, threshold)."""
    learning = require("piezo_ilc.service.learning")
    design: WaveformDesign = learning.WaveformDesign(
        step_size=params.step_size_m_per_rad,
        shear_gain=params.nominal_shear_gain_m_per_v,
        voltage_max=min(params.voltage_max, -params.voltage_min),
        contact_threshold=params.contact_threshold_v,
    )
    return design


class PlantSimulator:
    """Whole trials on one simulated actuator (implements ``runner.TrialSimulator``).

    Parameters
    ----------
    actuator : shipped actuator name or TOML path, or ready ``ActuatorParams``.
    table_length : length L of the waveform tables.
    """

    def __init__(
        self, actuator: str | Path | ActuatorParams, table_length: int = TABLE_LENGTH
    ) -> None:
        plant = require("piezo_ilc.sim_bus.plant")
        learning = require("piezo_ilc.service.learning")
        if isinstance(actuator, str | Path):
            try:
                self.params: ActuatorParams = plant.load_actuator(actuator)
            except ValueError as error:
                raise TrialDataError(f"cannot load actuator {actuator!r}: {error}") from error
        else:
            self.params = actuator
        self.name = self.params.name
        self.design = design_for(self.params)
        self.table_length = table_length
        self.nominal = learning.nominal_tables(self.design, table_length)
        self.nominal_volts: FloatArray = np.array(self.nominal.volts, dtype=np.float64)

    @property
    def step_size(self) -> float:
        return float(self.design.step_size)

    @property
    def sample_rate_hz(self) -> float:
        return float(self.params.sample_rate_hz)

    def time_axis(self, duration_s: float) -> FloatArray:
        count = round(duration_s * self.sample_rate_hz)
        if count < 2:
            raise TrialDataError(f"trial of {duration_s} s has fewer than two samples")
        t: FloatArray = np.arange(count) / self.sample_rate_hz
        return t

    def volts_for(self, command: Command, alpha: FloatArray) -> FloatArray:
        """(4, N) output voltages of a command along the angles ``alpha``.

        Sampled with the plant's own interpolation, so a zero offset reproduces
        ``run_trial`` bit for bit.
        """
        volts: FloatArray = sample_tables(command.tables_volts, alpha)
        offset = command.shear_offset_volts
        if offset is not None:
            if offset.shape != alpha.shape:
                raise TrialDataError(
                    f"shear offset has {offset.shape[0]} samples, trial has {alpha.shape[0]}"
                )
            for channel in SHEAR_CHANNELS:
                volts[channel] += offset
        return volts

    def run(self, command: Command, f_alpha: FAlpha, duration_s: float, seed: int) -> TrialData:
        """One trial from a fresh plant; position from the encoder counts.

        A command without a shear offset is exactly ``sim_bus.plant.run_trial``. With an
        offset, the same steps are taken (warm-up walk at f_α(0), then the trial) with the
        offset added to both shears during the recorded samples only.
        """
        plant_module = require("piezo_ilc.sim_bus.plant")
        try:
            if command.shear_offset_volts is None:
                record = plant_module.run_trial(
                    self.params, command.tables_volts, f_alpha, duration_s, seed=seed
                )
                return TrialData(
                    record.t, record.alpha, record.position_measured,
                    mean_frequency(f_alpha, duration_s),
                )
            return self._run_with_offset(command, f_alpha, duration_s, seed)
        except plant_module.PlantError as error:
            raise TrialDataError(f"plant refused the trial: {error}") from error

    def _run_with_offset(
        self, command: Command, f_alpha: FAlpha, duration_s: float, seed: int
    ) -> TrialData:
        trial_module = require("piezo_ilc.sim_bus.plant.trial")
        plant_module = require("piezo_ilc.sim_bus.plant")
        t = self.time_axis(duration_s)
        f_samples = trial_module.step_frequency_samples(f_alpha, t)
        alpha: FloatArray = trial_module.commutation_angle(t, f_samples, 0.0)
        plant = plant_module.StepperPlant(self.params, seed=seed)
        warmup_n = round(trial_module.DEFAULT_WARMUP_S * self.sample_rate_hz)
        if warmup_n > 0:
            lead = np.arange(-warmup_n, 0) / self.sample_rate_hz
            lead_alpha = 2.0 * np.pi * f_samples[0] * lead
            plant.step(sample_tables(command.tables_volts, lead_alpha))
        chunk = plant.step(self.volts_for(command, alpha))
        position = np.asarray(chunk.encoder_counts, dtype=np.float64) * self.params.metres_per_count
        return TrialData(t, alpha, position, mean_frequency(f_alpha, duration_s))

    def noise_floor(self, f_alpha: FAlpha, duration_s: float, seed: int) -> float:
        """RMS(e_td) with a perfect compensation of the α-reproducible part [m]."""
        plant_module = require("piezo_ilc.sim_bus.plant")
        floor: float = plant_module.noise_floor(
            self.params, f_alpha, duration_s, seed=seed, tables_volts=self.nominal_volts
        )
        return float(floor)
