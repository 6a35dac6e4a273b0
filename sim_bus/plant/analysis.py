"""Trend deviation, noise floor and the α-reproducibility experiment (paper Fig. 7)."""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
import numpy.typing as npt

from piezo_ilc.sim_bus.plant.errors import PlantInputError
from piezo_ilc.sim_bus.plant.params import ActuatorParams
from piezo_ilc.sim_bus.plant.reference import reference_tables
from piezo_ilc.sim_bus.plant.trial import StepFrequency, TrialRecord, run_trial, validated_tables

FloatArray = npt.NDArray[np.float64]

# The step frequencies of the paper's Fig. 7: 1, π, 2√6 and 8 Hz (not multiples of
# each other, so a disturbance fixed in time cannot line up in α by accident).
FIG7_FREQUENCIES_HZ = (1.0, math.pi, 2.0 * math.sqrt(6.0), 8.0)


def trend_deviation(alpha: npt.ArrayLike, error: npt.ArrayLike) -> FloatArray:
    """Error minus its least-squares trendline in α (the paper's e_td).

    Parameters
    ----------
    alpha : array_like, shape (n,)
        Commutation angle [rad], at least two distinct values.
    error : array_like, shape (n,)
        Tracking error [m].

    Returns
    -------
    ndarray, shape (n,)
        ``error − (a + b·α)`` with a, b from a least-squares fit.
    """
    a = np.asarray(alpha, dtype=np.float64)
    e = np.asarray(error, dtype=np.float64)
    if a.shape != e.shape or a.ndim != 1 or a.size < 2:
        raise PlantInputError(f"alpha and error must be equal-length 1-D, got {a.shape}, {e.shape}")
    centred = a - a.mean()
    spread = float(np.dot(centred, centred))
    if spread == 0.0:
        raise PlantInputError("alpha does not vary: no trendline")
    slope = float(np.dot(centred, e - e.mean())) / spread
    result: FloatArray = e - e.mean() - slope * centred
    return result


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
        raise PlantInputError(f"harmonics must be >= 1, got {harmonics}")
    orders = np.arange(1, harmonics + 1)
    phase = np.outer(a, orders)
    basis = np.hstack((np.ones((a.size, 1)), np.sin(phase), np.cos(phase)))
    theta, _, rank, _ = np.linalg.lstsq(basis, y, rcond=None)
    if rank < basis.shape[1]:
        raise PlantInputError(f"α samples support rank {rank} < {basis.shape[1]} basis terms")
    centred = y - y.mean()
    total = float(np.dot(centred, centred))
    if total == 0.0:
        return 1.0
    residual = y - basis @ theta
    return 1.0 - float(np.dot(residual, residual)) / total


def noise_floor(
    params: ActuatorParams,
    f_alpha: StepFrequency,
    duration_s: float,
    seed: int = 0,
    *,
    tables_volts: npt.ArrayLike | None = None,
) -> float:
    """RMS of e_td left after a perfect compensation of the α-reproducible disturbance.

    Computed by simulation: the same actuator with every α-reproducible source off
    (:meth:`ActuatorParams.without_alpha_reproducible`: nominal shear gains, no clamp
    tilt, no engagement offset, no hysteresis) driven with tables that are exact for it
    (by default :func:`reference_tables`), so what remains is encoder noise and
    quantisation, vibration and the rate effects (amplifier lag, creep) as configured.
    """
    clean = params.without_alpha_reproducible()
    tables = (
        reference_tables(clean) if tables_volts is None else validated_tables(tables_volts)
    )
    record = run_trial(clean, tables, f_alpha, duration_s, seed=seed)
    deviation = trend_deviation(record.alpha, record.error())
    return float(np.sqrt(np.mean(deviation**2)))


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
        raise PlantInputError(f"need >= 2 positive frequencies, got {frequencies_hz}")
    if grid_points < 16:
        raise PlantInputError(f"grid_points must be >= 16, got {grid_points}")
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
        error = record.error()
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
