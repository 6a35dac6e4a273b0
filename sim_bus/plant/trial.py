"""Whole-trial runner: waveform tables and an f_α(t) profile in, a full record out."""

from __future__ import annotations

import math
from collections.abc import Callable
from dataclasses import dataclass

import numpy as np
import numpy.typing as npt

from piezo_ilc.drivers.protocol.tables import sample_tables
from piezo_ilc.sim_bus.plant.errors import PlantInputError
from piezo_ilc.sim_bus.plant.params import ActuatorParams
from piezo_ilc.sim_bus.plant.plant import StepperPlant

FloatArray = npt.NDArray[np.float64]
IntArray = npt.NDArray[np.int64]
StepFrequency = float | Callable[[FloatArray], npt.ArrayLike]

# Walking before t = 0 settles the rate gain, the amplifier lags and the hysteresis memory,
# so a trial starts from the state of an actuator that was already stepping at f_α(0), as
# it is on the bench: at least this long, and at least one whole cycle (the hysteresis
# memory of a fresh plant is wiped only by a full cycle of each shear).
DEFAULT_WARMUP_S = 0.25
DEFAULT_WARMUP_CYCLES = 1.0


@dataclass(frozen=True)
class TrialRecord:
    """One simulated trial, sampled time-equidistantly at ``sample_rate_hz``."""

    t: FloatArray  # (n,) [s]
    alpha: FloatArray  # (n,) unwrapped commutation angle [rad]
    f_alpha: FloatArray  # (n,) step frequency [Hz]
    volts: FloatArray  # (4, n) c1 c2 s1 s2 [V]
    position_true: FloatArray  # (n,) [m]
    encoder_counts: IntArray  # (n,)
    position_measured: FloatArray  # (n,) counts · metres per count [m]
    step_size_m_per_rad: float
    sample_rate_hz: float


def validated_tables(tables_volts: npt.ArrayLike) -> FloatArray:
    """Tables as a float (4, L) array, L >= 2, finite; else :class:`PlantInputError`."""
    try:
        tables = np.array(tables_volts, dtype=np.float64)
    except (TypeError, ValueError) as exc:
        raise PlantInputError(f"tables must be numeric: {exc}") from exc
    if tables.ndim != 2 or tables.shape[0] != 4 or tables.shape[1] < 2:
        raise PlantInputError(f"tables must have shape (4, L) with L >= 2, got {tables.shape}")
    if not np.all(np.isfinite(tables)):
        raise PlantInputError("tables contain NaN or infinity")
    return tables


def step_frequency_samples(f_alpha: StepFrequency, t: FloatArray) -> FloatArray:
    """f_α evaluated at ``t`` as a finite float array of the same shape."""
    try:
        values = f_alpha(t) if callable(f_alpha) else f_alpha
        samples = np.broadcast_to(np.asarray(values, dtype=np.float64), t.shape).copy()
    except (TypeError, ValueError) as exc:
        raise PlantInputError(f"f_alpha must be a number or a vectorised t -> Hz: {exc}") from exc
    if not np.all(np.isfinite(samples)):
        raise PlantInputError("f_alpha gives NaN or infinity")
    return samples


def commutation_angle(t: FloatArray, f_samples: FloatArray, alpha0: float) -> FloatArray:
    """α = α₀ + 2π∫f_α dt by the trapezoidal rule on the sample grid."""
    increments = 0.5 * (f_samples[1:] + f_samples[:-1]) * np.diff(t)
    alpha: FloatArray = alpha0 + 2.0 * math.pi * np.concatenate(([0.0], np.cumsum(increments)))
    return alpha


def warmup_samples(
    f_alpha_hz: float,
    sample_rate_hz: float,
    warmup_s: float = DEFAULT_WARMUP_S,
    warmup_cycles: float = DEFAULT_WARMUP_CYCLES,
) -> int:
    """Samples of the warm-up walk at ``f_alpha_hz``: ``warmup_s`` or ``warmup_cycles``
    cycles, whichever is longer (only ``warmup_s`` when standing)."""
    duration = warmup_s
    if f_alpha_hz != 0.0:
        duration = max(duration, warmup_cycles / abs(f_alpha_hz))
    return round(duration * sample_rate_hz)


def run_trial(
    params: ActuatorParams,
    tables_volts: npt.ArrayLike,
    f_alpha: StepFrequency,
    duration_s: float,
    *,
    sample_rate_hz: float | None = None,
    seed: int = 0,
    alpha0: float = 0.0,
    warmup_s: float = DEFAULT_WARMUP_S,
    start_time_s: float = 0.0,
    warmup_cycles: float = DEFAULT_WARMUP_CYCLES,
) -> TrialRecord:
    """Simulate one trial of ``duration_s`` from a fresh plant (after a warm-up).

    The plant first walks at the constant f_α(0) for ``warmup_s`` or ``warmup_cycles``
    cycles, whichever is longer (:func:`warmup_samples`), ending at α₀; then the recorded
    trial runs with α = α₀ + 2π∫f_α dt and the tables interpolated at α.
    ``start_time_s`` is the plant's running time at the first recorded sample (only a
    drifting actuator depends on it).
    """
    tables = validated_tables(tables_volts)
    if not (math.isfinite(duration_s) and duration_s > 0.0):
        raise PlantInputError(f"duration_s must be a positive number, got {duration_s}")
    if not (math.isfinite(warmup_s) and warmup_s >= 0.0):
        raise PlantInputError(f"warmup_s must be >= 0, got {warmup_s}")
    if not (math.isfinite(warmup_cycles) and warmup_cycles >= 0.0):
        raise PlantInputError(f"warmup_cycles must be >= 0, got {warmup_cycles}")
    if not math.isfinite(alpha0):
        raise PlantInputError(f"alpha0 must be finite, got {alpha0}")
    if sample_rate_hz is not None and sample_rate_hz != params.sample_rate_hz:
        params = params.replace(sample_rate_hz=float(sample_rate_hz))
    rate = params.sample_rate_hz
    n = round(duration_s * rate)
    if n < 2:
        raise PlantInputError(f"duration_s {duration_s} gives fewer than 2 samples at {rate} Hz")
    t = np.arange(n) / rate
    f_samples = step_frequency_samples(f_alpha, t)
    alpha = commutation_angle(t, f_samples, alpha0)
    volts = sample_tables(tables, alpha)
    warmup_n = warmup_samples(float(f_samples[0]), rate, warmup_s, warmup_cycles)
    plant = StepperPlant(params, seed=seed, start_time_s=start_time_s - warmup_n / rate)
    if warmup_n > 0:
        lead = np.arange(-warmup_n, 0) / rate
        plant.step(sample_tables(tables, alpha0 + 2.0 * math.pi * f_samples[0] * lead))
    chunk = plant.step(volts)
    return TrialRecord(
        t=t,
        alpha=alpha,
        f_alpha=f_samples,
        volts=volts,
        position_true=chunk.position_true,
        encoder_counts=chunk.encoder_counts,
        position_measured=chunk.encoder_counts.astype(np.float64) * params.metres_per_count,
        step_size_m_per_rad=params.step_size_m_per_rad,
        sample_rate_hz=rate,
    )
