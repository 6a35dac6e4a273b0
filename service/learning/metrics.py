"""Per-trial error metrics, including the trendline deviation e_td of the paper."""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
import numpy.typing as npt

from piezo_ilc.service.learning.errors import MalformedTrial, NonFiniteData

FloatArray = npt.NDArray[np.float64]


@dataclass(frozen=True)
class TrialMetrics:
    """Summary of one trial's error e(α) [m].

    ``slope`` is the slope of e's best straight line in α [m/rad]; ``alpha_coverage`` the
    α span of the trial [rad] (2π = one whole cycle).
    """

    rms_error: float
    rms_trend_deviation: float
    slope: float
    max_abs_error: float
    sample_count: int
    alpha_coverage: float


def validated_trial(
    alpha: npt.ArrayLike, values: npt.ArrayLike, what: str = "error"
) -> tuple[FloatArray, FloatArray]:
    """``alpha`` and the trial's ``values`` (error or position) as checked 1-D float arrays."""
    a = np.asarray(alpha, dtype=np.float64)
    v = np.asarray(values, dtype=np.float64)
    if a.ndim != 1 or v.shape != a.shape or a.shape[0] < 2:
        raise MalformedTrial(
            f"alpha and {what} must be 1-D of equal length >= 2, got {a.shape} and {v.shape}"
        )
    if not (np.all(np.isfinite(a)) and np.all(np.isfinite(v))):
        raise NonFiniteData(f"alpha or {what} contains NaN or infinite values")
    return a, v


def _trend(a: FloatArray, e: FloatArray) -> tuple[float, float, float]:
    """Best line e ≈ offset + slope·(α − mean α): returns (mean α, offset, slope)."""
    centre = float(a.mean())
    x = a - centre  # centring makes the 2×2 normal equations diagonal
    sxx = float(x @ x)
    slope = float(x @ e) / sxx if sxx > 0.0 else 0.0
    return centre, float(e.mean()), slope


def trend_deviation(alpha: npt.ArrayLike, error: npt.ArrayLike) -> FloatArray:
    """e_td: the error minus its least-squares straight line in α.

    Parameters
    ----------
    alpha : array_like
        Unwrapped commutation angles [rad], shape (N,).
    error : array_like
        Error samples [m], shape (N,).

    Returns
    -------
    ndarray
        e_td [m], shape (N,).
    """
    a, e = validated_trial(alpha, error)
    centre, offset, slope = _trend(a, e)
    deviation: FloatArray = e - offset - slope * (a - centre)
    return deviation


def trial_metrics(alpha: npt.ArrayLike, error: npt.ArrayLike) -> TrialMetrics:
    """RMS error, RMS of e_td, trend slope, max |e|, sample count and α coverage."""
    a, e = validated_trial(alpha, error)
    centre, offset, slope = _trend(a, e)
    deviation = e - offset - slope * (a - centre)
    return TrialMetrics(
        rms_error=math.sqrt(float(e @ e) / e.shape[0]),
        rms_trend_deviation=math.sqrt(float(deviation @ deviation) / e.shape[0]),
        slope=slope,
        max_abs_error=float(np.max(np.abs(e))),
        sample_count=int(e.shape[0]),
        alpha_coverage=float(a.max() - a.min()),
    )
