"""The runner's view of the simulated actuator (``sim_bus.plant``): whole trials, no bus.

Every method's trial goes through the same path as ``sim_bus.plant.run_trial``: a fresh
``StepperPlant`` seeded for the trial (so every trial starts at the same position and
trial j has the same noise for every method), a warm-up walk at f_α(0), then the trial.
The output voltages are what the board puts out: one table sampled at α(t) (periodic
linear interpolation), or, for a rate-aware command, the blend of the knots' tables by
f_α(t) (``service.learning.blended_output``, the board's rule), plus the time-domain
method's per-sample shear offset when there is one.
"""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np

from piezo_ilc.drivers.protocol.tables import sample_tables
from piezo_ilc.service.experiments.analysis import NoiseFloor, noise_floors
from piezo_ilc.service.experiments.errors import TrialDataError
from piezo_ilc.service.experiments.trial import (
    SHEAR_CHANNELS,
    Command,
    FAlpha,
    FloatArray,
    TrialData,
    mean_frequency,
)
from piezo_ilc.service.learning import WaveformDesign, blended_output, nominal_tables
from piezo_ilc.sim_bus.plant import (
    ActuatorParams,
    PlantError,
    StepperPlant,
    load_actuator,
)
from piezo_ilc.sim_bus.plant.trial import (
    commutation_angle,
    step_frequency_samples,
    warmup_samples,
)

TABLE_LENGTH = 1024


def design_for(params: ActuatorParams) -> WaveformDesign:
    """The waveform design matching an actuator's design values (κ, ĉ, range, threshold)."""
    return WaveformDesign(
        step_size=params.step_size_m_per_rad,
        shear_gain=params.nominal_shear_gain_m_per_v,
        voltage_max=min(params.voltage_max, -params.voltage_min),
        contact_threshold=params.contact_threshold_v,
    )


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
        if isinstance(actuator, str | Path):
            try:
                self.params: ActuatorParams = load_actuator(actuator)
            except ValueError as error:
                raise TrialDataError(f"cannot load actuator {actuator!r}: {error}") from error
        else:
            self.params = actuator
        self.name = self.params.name
        self.design = design_for(self.params)
        self.table_length = table_length
        self.nominal = nominal_tables(self.design, table_length)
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

    def volts_for(
        self, command: Command, alpha: FloatArray, f_hz: FloatArray, offset: bool = True
    ) -> FloatArray:
        """(4, N) output voltages of a command along the angles ``alpha`` at the step
        frequencies ``f_hz`` (the board's output rule; the shear offset when ``offset``)."""
        knots = command.knots_for(float(np.median(f_hz)))
        if knots is None:
            volts: FloatArray = sample_tables(command.tables_volts, alpha)
        else:
            volts = blended_output(knots.frequencies_hz, knots.tables_volts, alpha, f_hz)
        shear_offset = command.shear_offset_volts
        if offset and shear_offset is not None:
            if shear_offset.shape != alpha.shape:
                raise TrialDataError(
                    f"shear offset has {shear_offset.shape[0]} samples, trial has "
                    f"{alpha.shape[0]}"
                )
            for channel in SHEAR_CHANNELS:
                volts[channel] += shear_offset
        return volts

    def run(
        self,
        command: Command,
        f_alpha: FAlpha,
        duration_s: float,
        seed: int,
        start_time_s: float = 0.0,
    ) -> TrialData:
        """One trial from a fresh plant; position from the encoder counts.

        The steps of ``sim_bus.plant.run_trial`` (warm-up walk at f_α(0), then the trial),
        with the command's output rule; the shear offset acts during the recorded samples
        only. ``start_time_s`` is the plant's running time (a drifting actuator).
        """
        try:
            t = self.time_axis(duration_s)
            f_samples = step_frequency_samples(f_alpha, t)
            alpha = commutation_angle(t, f_samples, 0.0)
            warmup_n = warmup_samples(float(f_samples[0]), self.sample_rate_hz)
            plant = StepperPlant(
                self.params, seed=seed,
                start_time_s=start_time_s - warmup_n / self.sample_rate_hz,
            )
            if warmup_n > 0:
                lead = np.arange(-warmup_n, 0) / self.sample_rate_hz
                lead_alpha = 2.0 * math.pi * f_samples[0] * lead
                plant.step(
                    self.volts_for(command, lead_alpha, np.full(warmup_n, f_samples[0]), False)
                )
            chunk = plant.step(self.volts_for(command, alpha, f_samples))
        except PlantError as error:
            raise TrialDataError(f"plant refused the trial: {error}") from error
        position = np.asarray(chunk.encoder_counts, dtype=np.float64) * self.params.metres_per_count
        return TrialData(t, alpha, position, mean_frequency(f_alpha, duration_s))

    def noise_floors(self, f_alpha: FAlpha, duration_s: float, seed: int) -> NoiseFloor:
        """RMS(e_td) and RMS(e) of the measurement alone for this trial [m]."""
        return noise_floors(self.params, f_alpha, duration_s, seed, tables_volts=self.nominal_volts)

    def noise_floor(self, f_alpha: FAlpha, duration_s: float, seed: int) -> float:
        """RMS(e_td) with a perfect compensation of everything but the measurement [m]."""
        return self.noise_floors(f_alpha, duration_s, seed).trend_deviation
