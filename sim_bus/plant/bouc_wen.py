"""Rate-independent Bouc–Wen hysteresis (exponent n = 1), solved in closed form.

The hysteretic voltage z obeys  dz = A·du − β·|du|·z − γ·du·|z|  and the strain voltage
is u − z. With n = 1 the equation is linear in z on every monotone run of u and for a
fixed sign of z, so each run has an exponential solution in the input increment Δ:

    rising, z ≥ 0:  z = z₊ + (z₀ − z₊)·exp(−(β+γ)·Δ),     z₊ = A/(β+γ)
    rising, z < 0:  z = z₋ + (z₀ − z₋)·exp(−(β−γ)·Δ),     z₋ = A/(β−γ)   until z = 0

A falling run is the rising one of (−u, −z). Only the run end values need a Python loop;
the samples are filled vectorised. The parameters are derived from the same two numbers
as the Prandtl–Ishlinskii model so the two are interchangeable (docs/simulator.md).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import numpy.typing as npt

FloatArray = npt.NDArray[np.float64]

# β/γ = 3 (β > γ keeps the loop's two branches convex, the usual piezo shape).
BETA_SHARE = 0.75


@dataclass(frozen=True)
class BoucWenShape:
    """Bouc–Wen coefficients A [1], β and γ [1/V]."""

    a: float
    beta: float
    gamma: float

    @classmethod
    def from_fraction(cls, fraction: float, width_v: float) -> BoucWenShape:
        """Coefficients giving, right after a reversal, the slope 1 − ``fraction`` (as the
        Prandtl–Ishlinskii bank does) and 95 % saturation after 2·``width_v`` volts."""
        decay = 1.5 / width_v  # β + γ: exp(−3) after 2·width
        beta = BETA_SHARE * decay
        gamma = decay - beta
        # slope after a reversal from saturation is 1 − 2βA/(β+γ)
        return cls(a=fraction * decay / (2.0 * beta), beta=beta, gamma=gamma)


def _rising(delta: FloatArray | float, z0: FloatArray | float, shape: BoucWenShape) -> FloatArray:
    """z after a rising input increment ``delta`` >= 0 from ``z0`` (vectorised)."""
    d = np.asarray(delta, dtype=np.float64)
    start = np.asarray(z0, dtype=np.float64)
    plus_rate = shape.beta + shape.gamma
    minus_rate = shape.beta - shape.gamma
    plus_limit = shape.a / plus_rate
    minus_limit = shape.a / minus_rate
    positive = plus_limit + (start - plus_limit) * np.exp(-plus_rate * d)
    negative_start = np.minimum(start, 0.0)
    crossing = np.log((minus_limit - negative_start) / minus_limit) / minus_rate
    still_negative = minus_limit + (negative_start - minus_limit) * np.exp(-minus_rate * d)
    after_crossing = plus_limit * (1.0 - np.exp(-plus_rate * np.maximum(d - crossing, 0.0)))
    negative = np.where(d < crossing, still_negative, after_crossing)
    result: FloatArray = np.where(start >= 0.0, positive, negative)
    return result


def bouc_wen(
    u: FloatArray, u_previous: float, z_previous: float, shape: BoucWenShape
) -> tuple[FloatArray, float]:
    """Hysteretic voltage z after each sample of ``u`` and the final z.

    Parameters
    ----------
    u : ndarray, shape (n,)
        Input samples [V].
    u_previous : float
        Input before ``u[0]``.
    z_previous : float
        z before ``u[0]`` [V].
    shape : BoucWenShape
        Coefficients.
    """
    n = u.shape[0]
    step = np.diff(u, prepend=u_previous)
    rising = step >= 0.0
    boundaries = np.flatnonzero(rising[1:] != rising[:-1]) + 1
    starts = np.concatenate(([0], boundaries)).tolist()
    ends = [*(boundaries - 1).tolist(), n - 1]
    run_z0 = np.empty(len(starts))
    run_u0 = np.empty(len(starts))
    z = z_previous
    last_u = u_previous
    for index, (start, end) in enumerate(zip(starts, ends, strict=True)):
        run_z0[index] = z
        run_u0[index] = last_u
        sign = 1.0 if rising[start] else -1.0
        z = sign * float(_rising(sign * (u[end] - last_u), sign * z, shape))
        last_u = float(u[end])
    if boundaries.size:
        run_marks = np.zeros(n, dtype=np.intp)
        run_marks[boundaries] = 1
        run_of_sample = np.cumsum(run_marks)
    else:
        run_of_sample = np.zeros(n, dtype=np.intp)
    sign_of_sample = np.where(rising[np.asarray(starts)][run_of_sample], 1.0, -1.0)
    delta = sign_of_sample * (u - run_u0[run_of_sample])
    values: FloatArray = sign_of_sample * _rising(
        delta, sign_of_sample * run_z0[run_of_sample], shape
    )
    # |z| <= A/(β−γ) on every path, so finite input keeps the state finite.
    return values, z
