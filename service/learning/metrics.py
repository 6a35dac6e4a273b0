"""The tracking error of a trial and its metrics, including the paper's trendline deviation.

``tracking_error`` is the one definition of e used by the learner, the CLI, the
experiments and the daemon: e = κα − y with its mean removed, so that no single sample's
noise becomes an offset and RMS(e) of a perfect actuator is the measurement noise.
"""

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

    ``rms_error`` and ``max_abs_error`` are of e with its mean removed (the offset is not
    an error: see :func:`tracking_error`); ``slope`` is the slope of e's best straight line
    in α [m/rad]; ``alpha_coverage`` the α span of the trial [rad] (2π = one whole cycle).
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


def tracking_error(
    alpha: npt.ArrayLike, position: npt.ArrayLike, step_size: float
) -> FloatArray:
    r"""Tracking error of a trial with its offset removed.

    .. math:: e_k = \kappa(\alpha_k - \bar\alpha) - (y_k - \bar y)

    The reference κα is defined only up to where the trial starts, so the position offset
    is not an error; removing the mean (rather than referencing the first sample, whose
    noise would become an offset of the whole trial, floor √2·σ) leaves RMS(e) of an
    actuator that follows κα exactly at σ·√(1 − 1/N), the measurement noise.

    Parameters
    ----------
    alpha : array_like
        Unwrapped commutation angles [rad], shape (N,), N >= 2.
    position : array_like
        Measured positions [m], shape (N,), any offset.
    step_size : float
        κ [m/rad].

    Returns
    -------
    ndarray
        e [m], shape (N,), mean zero.
    """
    a, y = validated_trial(alpha, position, "position")
    if not (math.isfinite(step_size) and step_size > 0.0):
        raise MalformedTrial(f"step size must be finite and > 0, got {step_size!r}")
    error: FloatArray = step_size * (a - a.mean()) - (y - y.mean())
    return error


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
    """RMS error, RMS of e_td, trend slope, max |e|, sample count and α coverage.

    The error's mean is removed before RMS and max (so an error referenced to any sample
    gives the figures of :func:`tracking_error`).
    """
    a, e = validated_trial(alpha, error)
    centre, offset, slope = _trend(a, e)
    deviation = e - offset - slope * (a - centre)
    centred = e - offset
    return TrialMetrics(
        rms_error=math.sqrt(float(centred @ centred) / e.shape[0]),
        rms_trend_deviation=math.sqrt(float(deviation @ deviation) / e.shape[0]),
        slope=slope,
        max_abs_error=float(np.max(np.abs(centred))),
        sample_count=int(e.shape[0]),
        alpha_coverage=float(a.max() - a.min()),
    )
