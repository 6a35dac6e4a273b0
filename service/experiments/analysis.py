"""What a simulated trial measured: noise floor, α-reproducibility (paper Fig. 7), harmonic
content. Built on the learning core's single definitions of the tracking error and the
trendline deviation (``service.learning.tracking_error``, ``trend_deviation``), so the
plant (``sim_bus.plant``) stays pure physics.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
import numpy.typing as npt

from piezo_ilc.service.experiments.errors import TrialDataError
from piezo_ilc.service.learning import tracking_error, trend_deviation
from piezo_ilc.sim_bus.plant import ActuatorParams, TrialRecord, run_trial
from piezo_ilc.sim_bus.plant.reference import reference_tables
from piezo_ilc.sim_bus.plant.trial import StepFrequency, validated_tables

FloatArray = npt.NDArray[np.float64]

# The step frequencies of the paper's Fig. 7: 1, π, 2√6 and 8 Hz (not multiples of
# each other, so a disturbance fixed in time cannot line up in α by accident).
FIG7_FREQUENCIES_HZ = (1.0, math.pi, 2.0 * math.sqrt(6.0), 8.0)


def record_error(record: TrialRecord) -> FloatArray:
    """The tracking error of a simulated trial (measured position, offset removed) [m]."""
    return tracking_error(record.alpha, record.position_measured, record.step_size_m_per_rad)


def rms(values: npt.ArrayLike) -> float:
    """Root mean square."""
    array = np.asarray(values, dtype=np.float64)
    return float(np.sqrt(np.mean(array * array)))

def harmonic_energy_fraction(
    alpha: npt.ArrayLike, signal: npt.ArrayLike, harmonics: int
) -> float:
    """Share of the variance of ``signal`` carried by α-harmonics 1…``harmonics``.

    A least-squares fit on sin(kα), cos(kα), k = 1…harmonics (plus a constant); the
    fit's design matrix is rank-checked so too few distinct angles raise.
    """
    a = np.asarray(alpha, dtype=np.float64)
    y = np.asarray(signal, dtype=np.float64)
    if harmonics < 1:
        raise TrialDataError(f"harmonics must be >= 1, got {harmonics}")
    orders = np.arange(1, harmonics + 1)
    phase = np.outer(a, orders)
    basis = np.hstack((np.ones((a.size, 1)), np.sin(phase), np.cos(phase)))
    theta, _, rank, _ = np.linalg.lstsq(basis, y, rcond=None)
    if rank < basis.shape[1]:
        raise TrialDataError(f"α samples support rank {rank} < {basis.shape[1]} basis terms")
    centred = y - y.mean()
    total = float(np.dot(centred, centred))
    if total == 0.0:
        return 1.0
    residual = y - basis @ theta
    return 1.0 - float(np.dot(residual, residual)) / total


@dataclass(frozen=True)
class NoiseFloor:
    """What a perfect compensation leaves of one trial: RMS(e_td) and RMS(e) [m]."""

    trend_deviation: float
    error: float


def noise_floors(
    params: ActuatorParams,
    f_alpha: StepFrequency,
    duration_s: float,
    seed: int = 0,
    *,
    tables_volts: npt.ArrayLike | None = None,
) -> NoiseFloor:
    """RMS(e_td) and RMS(e) of the measurement alone: the floor of both figures.

    Computed by simulation: the same trial (f_α profile, duration, seed, so the same noise
    realisation) on the actuator with every disturbance of the mechanics off
    (:meth:`ActuatorParams.measurement_only`: no α-reproducible source, no rate effect,
    no drift) driven with tables exact for it (:func:`reference_tables` by default), so
    what remains is the encoder's noise and quantisation and the vibration. A learner
    that also learns the rate effects (the α-periodic part that depends on f_α, the slope
    change) can reach it at every frequency.
    """
    clean = params.measurement_only()
    tables = (
        reference_tables(clean) if tables_volts is None else validated_tables(tables_volts)
    )
    record = run_trial(clean, tables, f_alpha, duration_s, seed=seed)
    error = record_error(record)
    return NoiseFloor(rms(trend_deviation(record.alpha, error)), rms(error))


def noise_floor(
    params: ActuatorParams,
    f_alpha: StepFrequency,
    duration_s: float,
    seed: int = 0,
    *,
    tables_volts: npt.ArrayLike | None = None,
) -> float:
    """RMS(e_td) floor of a trial [m] (:func:`noise_floors`)."""
    return noise_floors(
        params, f_alpha, duration_s, seed, tables_volts=tables_volts
    ).trend_deviation


@dataclass(frozen=True)
class AlphaReproducibility:
    """e_td of trials at several step frequencies, in time and in α (paper Fig. 7)."""

    frequencies_hz: tuple[float, ...]
    records: tuple[TrialRecord, ...]
    alpha_grid: FloatArray  # (g,) common α range of all trials [rad]
    e_td_alpha: FloatArray  # (k, g) e_td on the α grid [m]
    time_grid: FloatArray  # (g,) common time range [s]
    e_td_time: FloatArray  # (k, g) e_td on the time grid [m]
    correlation_alpha: FloatArray  # (k, k)
    correlation_time: FloatArray  # (k, k)

    @staticmethod
    def _pairs(matrix: FloatArray) -> FloatArray:
        upper = np.triu_indices(matrix.shape[0], k=1)
        result: FloatArray = matrix[upper]
        return result

    @property
    def min_correlation_alpha(self) -> float:
        """Smallest pairwise correlation in the α domain."""
        return float(self._pairs(self.correlation_alpha).min())

    @property
    def max_abs_correlation_time(self) -> float:
        """Largest pairwise |correlation| in the time domain."""
        return float(np.abs(self._pairs(self.correlation_time)).max())


def alpha_reproducibility(
    params: ActuatorParams,
    tables_volts: npt.ArrayLike,
    frequencies_hz: tuple[float, ...] = FIG7_FREQUENCIES_HZ,
    duration_s: float = 2.0,
    *,
    seed: int = 0,
    grid_points: int = 2048,
) -> AlphaReproducibility:
    """Run one constant-f_α trial per frequency and compare e_td in time and in α.

    Every trial lasts ``duration_s``. In time, e_td (detrended over the whole trial) is
    compared on a common time grid; in α, each trial is cut to the α range all trials
    cover, detrended there and compared on a common α grid. Correlations are Pearson
    coefficients between the resampled curves.
    """
    tables = validated_tables(tables_volts)
    if len(frequencies_hz) < 2 or any(not (f > 0.0 and math.isfinite(f)) for f in frequencies_hz):
        raise TrialDataError(f"need >= 2 positive frequencies, got {frequencies_hz}")
    if grid_points < 16:
        raise TrialDataError(f"grid_points must be >= 16, got {grid_points}")
    records = tuple(
        run_trial(params, tables, f, duration_s, seed=seed + index)
        for index, f in enumerate(frequencies_hz)
    )
    common_alpha = min(float(r.alpha[-1] - r.alpha[0]) for r in records)
    alpha_grid = np.linspace(0.0, common_alpha, grid_points)
    time_grid = np.linspace(0.0, float(records[0].t[-1]), grid_points)
    in_alpha = np.empty((len(records), grid_points))
    in_time = np.empty((len(records), grid_points))
    for row, record in enumerate(records):
        error = record_error(record)
        relative = record.alpha - record.alpha[0]
        window = relative <= common_alpha
        in_alpha[row] = np.interp(
            alpha_grid, relative[window], trend_deviation(relative[window], error[window])
        )
        in_time[row] = np.interp(time_grid, record.t, trend_deviation(record.alpha, error))
    return AlphaReproducibility(
        frequencies_hz=tuple(frequencies_hz),
        records=records,
        alpha_grid=alpha_grid,
        e_td_alpha=in_alpha,
        time_grid=time_grid,
        e_td_time=in_time,
        correlation_alpha=np.corrcoef(in_alpha),
        correlation_time=np.corrcoef(in_time),
    )
