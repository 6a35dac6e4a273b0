"""Trial data handed between the simulator adapter, the methods and the runner.

A *command* is what a method asks the actuator to do in one trial: waveform tables
(indexed by the commutation angle) or, for the rate-aware method, tables at knot
frequencies that the board blends by f_α, and, for time-domain methods only, an extra
shear voltage indexed by sample number. A *trial* is what came back: time, unwrapped
angle and measured position (the tracking error is ``service.learning.tracking_error``).
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass

import numpy as np
import numpy.typing as npt

from piezo_ilc.service.experiments.errors import TrialDataError

FloatArray = npt.NDArray[np.float64]
FAlpha = float | Callable[[FloatArray], FloatArray]

SHEAR_CHANNELS = (2, 3)  # rows s1, s2 of a (4, L) table, order c1 c2 s1 s2


@dataclass(frozen=True)
class KnotSet:
    """Tables held at knot frequencies of one walking direction, blended by the board.

    Attributes
    ----------
    frequencies_hz : (K,) |f_α| of the knots, increasing [Hz].
    tables_volts : (K, 4, L) their tables.
    """

    frequencies_hz: FloatArray
    tables_volts: FloatArray

    def __post_init__(self) -> None:
        f, tables = self.frequencies_hz, self.tables_volts
        if f.ndim != 1 or f.shape[0] < 1 or np.any(f <= 0.0) or np.any(np.diff(f) <= 0.0):
            raise TrialDataError(f"knot frequencies must be > 0 and increasing, got {f}")
        if tables.ndim != 3 or tables.shape[:2] != (f.shape[0], 4):
            raise TrialDataError(f"knot tables must have shape (K, 4, L), got {tables.shape}")
        if not np.all(np.isfinite(tables)):
            raise TrialDataError("knot tables contain NaN or infinity")


@dataclass(frozen=True)
class Command:
    """Inputs of one trial.

    Attributes
    ----------
    tables_volts : (4, L) waveform tables, c1 c2 s1 s2, entry i at α_i = 2π·i/L (for a
        rate-aware command: the tables at the first forward knot, for plots).
    shear_offset_volts : optional (N,) voltage added to both shear channels at sample k
        (only the time-domain ILC uses it; ``None`` for every α-domain method).
    knots : optional (forward, backward) knot sets: the board then runs the blend of the
        set of the trial's direction by f_α instead of ``tables_volts``.
    """

    tables_volts: FloatArray
    shear_offset_volts: FloatArray | None = None
    knots: tuple[KnotSet, KnotSet] | None = None

    def __post_init__(self) -> None:
        tables = self.tables_volts
        if tables.ndim != 2 or tables.shape[0] != 4 or tables.shape[1] < 2:
            raise TrialDataError(f"tables must have shape (4, L), got {tables.shape}")
        if not np.all(np.isfinite(tables)):
            raise TrialDataError("tables contain NaN or infinity")
        offset = self.shear_offset_volts
        if offset is not None and (offset.ndim != 1 or not np.all(np.isfinite(offset))):
            raise TrialDataError("shear offset must be a finite 1-D array")

    def knots_for(self, f_alpha_hz: float) -> KnotSet | None:
        """The knot set the board runs walking at ``f_alpha_hz`` (None: one table)."""
        if self.knots is None:
            return None
        return self.knots[0] if f_alpha_hz >= 0.0 else self.knots[1]


@dataclass(frozen=True)
class TrialData:
    """Samples of one finished trial (time-equidistant).

    Attributes
    ----------
    t : (N,) sample times [s].
    alpha : (N,) unwrapped commutation angle [rad].
    position : (N,) measured position [m].
    f_alpha_mean : mean step frequency of the trial [Hz].
    """

    t: FloatArray
    alpha: FloatArray
    position: FloatArray
    f_alpha_mean: float

    def __post_init__(self) -> None:
        n = self.t.shape
        if self.t.ndim != 1 or self.alpha.shape != n or self.position.shape != n:
            raise TrialDataError(
                f"t, alpha, position must be equal-length 1-D arrays, got "
                f"{self.t.shape}, {self.alpha.shape}, {self.position.shape}"
            )
        if n[0] < 2:
            raise TrialDataError("a trial needs at least two samples")
        for name in ("t", "alpha", "position"):
            if not np.all(np.isfinite(getattr(self, name))):
                raise TrialDataError(f"trial {name} contains NaN or infinity")

    @property
    def sample_count(self) -> int:
        return int(self.t.shape[0])


def alpha_of_time(f_alpha: FAlpha, t: FloatArray) -> FloatArray:
    """Unwrapped commutation angle ``α(t) = 2π ∫₀ᵗ f_α dτ`` by the trapezoidal rule [rad]."""
    if callable(f_alpha):
        frequency = np.asarray(f_alpha(t), dtype=np.float64)
        if frequency.shape != t.shape:
            frequency = np.broadcast_to(frequency, t.shape).astype(np.float64)
        steps = 0.5 * (frequency[1:] + frequency[:-1]) * np.diff(t)
        cycles = np.concatenate(([0.0], np.cumsum(steps)))
        alpha: FloatArray = 2.0 * np.pi * cycles
        return alpha
    constant: FloatArray = 2.0 * np.pi * float(f_alpha) * (t - t[0])
    return constant


def mean_frequency(f_alpha: FAlpha, duration_s: float) -> float:
    """Mean step frequency of a profile over ``[0, duration_s]`` [Hz]."""
    if not callable(f_alpha):
        return float(f_alpha)
    t = np.linspace(0.0, duration_s, 1001)
    return float(alpha_of_time(f_alpha, t)[-1] / (2.0 * np.pi * duration_s))
