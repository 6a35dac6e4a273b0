"""The walking piezo stepper: voltages in, true position and encoder counts out.

Signal path per output sample (see docs/simulator.md for the physics and every value):

    volts (c1 c2 s1 s2) ─ amplifier/charge lag ─┬─ clamps ─ contact, normal force, tilt leak
                                                 └─ shears ─ hysteresis ─ rate gain ─ tip x
    tips + contacts ─ quasi-static contact mechanics (stick/slip) ─ mover x ─ encoder counts

State is carried between calls, so feeding the samples chunk by chunk gives the same
result as one call (to rounding, ~1e-22 m; the random stream is drawn sample by sample,
so the noise is identical).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
import numpy.typing as npt
from scipy.signal import lfilter

from piezo_ilc.sim_bus.plant.bouc_wen import BoucWenShape, bouc_wen
from piezo_ilc.sim_bus.plant.errors import PlantInputError
from piezo_ilc.sim_bus.plant.mechanics import ContactState, contact_mechanics
from piezo_ilc.sim_bus.plant.operators import clamp_scan, play_mean
from piezo_ilc.sim_bus.plant.params import DRIFT_FACTOR_BOUNDS, ActuatorParams

FloatArray = npt.NDArray[np.float64]
IntArray = npt.NDArray[np.int64]

# The rate gain saturates a decade below the reference rate, so a standing actuator
# creeps to a finite extension instead of log(0).
CREEP_RATE_FLOOR = 0.1
# Below this many operator·samples one doubling scan over both banks beats the run
# bookkeeping of the threshold lookup (measured: crossover near 500 samples for 6 operators).
SMALL_CHUNK_ELEMENTS = 3_000


@dataclass(frozen=True)
class PlantChunk:
    """Plant output for one chunk of voltage samples."""

    position_true: FloatArray  # (n,) mover position [m]
    encoder_counts: IntArray  # (n,) interpolated encoder counts


class StepperPlant:
    """Simulated actuator, stepped with voltage samples at ``params.sample_rate_hz``.

    ``start_time_s`` is the plant's running time at its first sample; only the slow drift
    (off by default) depends on it, so consecutive trials of one drifting actuator can each
    start where the last one ended.
    """

    def __init__(self, params: ActuatorParams, seed: int = 0, start_time_s: float = 0.0) -> None:
        if not math.isfinite(start_time_s):
            raise PlantInputError(f"start_time_s must be finite, got {start_time_s}")
        self.params = params
        self.seed = seed
        self.start_time_s = float(start_time_s)
        widths = np.arange(1, params.hysteresis_operators + 1, dtype=np.float64)
        self._play_widths = widths * (params.hysteresis_max_width_v / widths.size)
        self._amp_pole = np.array(
            [
                math.exp(-1.0 / (params.sample_rate_hz * tau))
                for tau in (
                    params.clamp_time_constant_s,
                    params.clamp_time_constant_s,
                    params.shear_time_constant_s,
                    params.shear_time_constant_s,
                )
            ]
        )
        self._bouc_wen_shape = BoucWenShape.from_fraction(
            params.hysteresis_fraction, params.hysteresis_max_width_v
        )
        self._creep_pole = math.exp(-1.0 / (params.sample_rate_hz * params.creep_time_constant_s))
        self.reset()

    def reset(self) -> None:
        """Back to rest at x = 0: virgin hysteresis, no creep history, encoder at zero."""
        self._rng = np.random.default_rng(self.seed)
        self._sample_index = 0
        self._amp_state: FloatArray | None = None  # lfilter states, set by the first sample
        self._last_volts: FloatArray | None = None  # lagged volts of the previous sample
        self._play_state = np.zeros((2, self._play_widths.size))
        self._bouc_wen_state = np.zeros(2)  # hysteretic voltage z of each shear [V]
        self._rate_state = np.zeros((2, 1))  # lfilter state of the smoothed |dV/dt|
        self._last_tip: FloatArray | None = None
        self._contact = ContactState(
            in_contact=(False, False), anchor_offset=np.zeros(2), mover_position=0.0
        )
        self._encoder_phase = 0.0
        self._encoder_periods = 0
        self.saturated_samples = 0

    @property
    def mover_position(self) -> float:
        """True mover position after the last sample [m]."""
        return self._contact.mover_position

    @property
    def samples_done(self) -> int:
        """Output samples simulated since the last reset."""
        return self._sample_index

    def step(self, volts: npt.ArrayLike) -> PlantChunk:
        """Simulate ``volts`` (4, n): channels c1, c2, s1, s2, one column per sample."""
        u = self._validated(volts)
        n = u.shape[1]
        if n == 0:
            return PlantChunk(np.zeros(0), np.zeros(0, dtype=np.int64))
        lagged = self._amplifier(u)
        tip = self._shear_tips(lagged)
        position = self._mechanics(tip, lagged[0:2])
        counts = self._encoder(position)
        self._last_volts = lagged[:, -1].copy()
        self._last_tip = tip[:, -1].copy()
        self._sample_index += n
        return PlantChunk(position_true=position, encoder_counts=counts)

    def _validated(self, volts: npt.ArrayLike) -> FloatArray:
        try:
            u = np.array(volts, dtype=np.float64)
        except (TypeError, ValueError) as exc:
            raise PlantInputError(f"volts must be a numeric array: {exc}") from exc
        if u.ndim != 2 or u.shape[0] != 4:
            raise PlantInputError(f"volts must have shape (4, n), got {u.shape}")
        if not np.all(np.isfinite(u)):
            raise PlantInputError("volts contain NaN or infinity")
        low, high = self.params.voltage_min, self.params.voltage_max
        outside = (u < low) | (u > high)
        if outside.any():
            # The amplifier saturates at its rails; counted so a caller can see it happen.
            self.saturated_samples += int(np.count_nonzero(outside.any(axis=0)))
            np.clip(u, low, high, out=u)
        return u

    def _amplifier(self, u: FloatArray) -> FloatArray:
        """First-order amplifier/charge lag per channel (held DAC sample, exact pole)."""
        if not self.params.amplifier_lag:
            return u
        if self._amp_state is None:
            # As if the first sample had always been applied: DF-II-T state = pole·u.
            self._amp_state = self._amp_pole[:, None] * u[:, 0:1]
        out = np.empty_like(u)
        for rows in (slice(0, 2), slice(2, 4)):  # clamps share a pole, so do shears
            pole = float(self._amp_pole[rows.start])
            out[rows], self._amp_state[rows] = lfilter(
                [1.0 - pole], [1.0, -pole], u[rows], axis=-1, zi=self._amp_state[rows]
            )
        return out

    def _shear_tips(self, lagged: FloatArray) -> FloatArray:
        """Tangential tip position of each group [m]: shear strain plus clamp tilt leak."""
        params = self.params
        previous = self._last_volts if self._last_volts is not None else lagged[:, 0]
        shear = lagged[2:4]
        shear_previous = previous[2:4]
        strain_volts = self._strain(shear, shear_previous)
        gains = np.array(params.shear_gains_m_per_v)[:, None] * self._rate_gain(
            shear, shear_previous
        )
        if params.shear_gain_drift_per_minute != 0.0:
            gains = gains * self._drift(params.shear_gain_drift_per_minute, shear.shape[1])
        tilts = np.array([params.clamp_tilt_group1_rad, params.clamp_tilt_group2_rad])[:, None]
        clamp_extension = params.clamp_gain_m_per_v * (lagged[0:2] - params.contact_threshold_v)
        tips: FloatArray = gains * strain_volts + tilts * clamp_extension
        return tips

    def _strain(self, shear: FloatArray, previous: FloatArray) -> FloatArray:
        """Strain voltage of both shears (static gain 1).

        Prandtl–Ishlinskii: (1 − f)·u + f·mean of play operators; Bouc–Wen: u − z.
        """
        params = self.params
        if params.hysteresis_model == "none" or params.hysteresis_fraction == 0.0:
            return shear
        strain = np.empty_like(shear)
        if params.hysteresis_model == "bouc-wen":
            for group in range(2):
                z, self._bouc_wen_state[group] = bouc_wen(
                    shear[group], float(previous[group]), float(self._bouc_wen_state[group]),
                    self._bouc_wen_shape,
                )
                strain[group] = shear[group] - z
            return strain
        widths = self._play_widths
        if self._last_volts is None:
            self._play_state = np.clip(
                0.0, shear[:, 0:1] - widths[None, :], shear[:, 0:1] + widths[None, :]
            )
        plays = np.empty_like(shear)
        if shear.shape[1] * widths.size <= SMALL_CHUNK_ELEMENTS:
            # Small chunks: one doubling scan over both banks beats the run bookkeeping.
            band = widths[None, :, None]
            bank = clamp_scan(shear[:, None, :] - band, shear[:, None, :] + band, self._play_state)
            plays[:] = bank.mean(axis=1)
            self._play_state = bank[:, :, -1].copy()
        else:
            for group in range(2):
                plays[group], self._play_state[group] = play_mean(
                    shear[group], float(previous[group]), widths, self._play_state[group]
                )
        fraction = params.hysteresis_fraction
        strain[:] = (1.0 - fraction) * shear + fraction * plays
        return strain

    def _rate_gain(self, shear: FloatArray, previous: FloatArray) -> FloatArray:
        """Gain factor 1 − γ·log10((ρ̄ + 0.1ρ_ref)/(1.1ρ_ref)), ρ̄ the smoothed |dV/dt|."""
        params = self.params
        if not params.creep or params.creep_per_decade == 0.0:
            return np.ones_like(shear)
        rate = np.abs(np.diff(shear, axis=1, prepend=previous[:, None])) * params.sample_rate_hz
        pole = self._creep_pole
        smoothed, self._rate_state = lfilter(
            [1.0 - pole], [1.0, -pole], rate, axis=-1, zi=self._rate_state
        )
        reference = params.creep_reference_rate_v_per_s
        floor = CREEP_RATE_FLOOR * reference
        gain: FloatArray = 1.0 - params.creep_per_decade * np.log10(
            (smoothed + floor) / (reference + floor)
        )
        return gain

    def _drift(self, per_minute: float, n: int) -> FloatArray:
        """Drift factor 1 + rate·t/60 s of the next ``n`` samples, t the running time."""
        t = self.start_time_s + (self._sample_index + np.arange(n)) / self.params.sample_rate_hz
        factor: FloatArray = np.clip(1.0 + per_minute * t / 60.0, *DRIFT_FACTOR_BOUNDS)
        return factor

    def _mechanics(self, tip: FloatArray, clamp_volts: FloatArray) -> FloatArray:
        """Mover position at the output samples, contacts resolved on the sub-step grid."""
        params = self.params
        substeps = params.contact_substeps
        slip_scale = None
        if params.slip_deflection_drift_per_minute != 0.0:
            slip_scale = np.repeat(
                self._drift(params.slip_deflection_drift_per_minute, tip.shape[1]), substeps
            )
        if substeps > 1:
            last_tip = self._last_tip if self._last_tip is not None else tip[:, 0]
            last_clamp = (
                self._last_volts[0:2] if self._last_volts is not None else clamp_volts[:, 0]
            )
            fraction = np.arange(1, substeps + 1, dtype=np.float64) / substeps
            tip = _refine(last_tip, tip, fraction)
            clamp_volts = _refine(last_clamp, clamp_volts, fraction)
        position, self._contact = contact_mechanics(
            tip, clamp_volts, self._contact, params, slip_scale
        )
        result: FloatArray = position[substeps - 1 :: substeps]
        return result

    def _encoder(self, position: FloatArray) -> IntArray:
        """Sin/cos encoder: noisy quadrature signals, atan2 interpolation, period counter."""
        params = self.params
        n = position.size
        measured = position
        if params.vibration_amplitude_m > 0.0:
            t = (self._sample_index + np.arange(n)) / params.sample_rate_hz
            measured = position + params.vibration_amplitude_m * np.sin(
                2.0 * np.pi * params.vibration_frequency_hz * t
            )
        phase = (2.0 * np.pi / params.encoder_period_m) * measured
        sine = np.sin(phase)
        cosine = np.cos(phase)
        if params.encoder_noise_m > 0.0:
            # Signal noise σ on unit-amplitude sin/cos is σ rad of phase noise.
            sigma = 2.0 * np.pi * params.encoder_noise_m / params.encoder_period_m
            noise = self._rng.standard_normal((n, 2)) * sigma  # drawn sample by sample
            sine = sine + noise[:, 0]
            cosine = cosine + noise[:, 1]
        wrapped = np.arctan2(sine, cosine)
        jumps = np.diff(wrapped, prepend=self._encoder_phase)
        wraps = -np.rint(jumps / (2.0 * np.pi)).astype(np.int64)
        periods = self._encoder_periods + np.cumsum(wraps)
        self._encoder_phase = float(wrapped[-1])
        self._encoder_periods = int(periods[-1])
        per_period = params.encoder_counts_per_period
        fine = np.floor(wrapped * (per_period / (2.0 * np.pi))).astype(np.int64)
        counts: IntArray = periods * per_period + fine
        return counts


def _refine(last: FloatArray, current: FloatArray, fraction: FloatArray) -> FloatArray:
    """Linear interpolation from the previous sample to each sample on a sub-step grid."""
    previous = np.concatenate((last[:, None], current[:, :-1]), axis=1)
    fine = previous[:, :, None] + (current - previous)[:, :, None] * fraction
    result: FloatArray = fine.reshape(current.shape[0], -1)
    return result
