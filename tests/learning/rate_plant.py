"""A pure-gain walking plant whose rate effects are exactly linear in ln f_α.

The mover follows the board's output (the blend of the knots' tables by f_α, through the
shear gain c) and on top walks κ·a·ln|f| further per radian and carries the α-periodic
disturbance d₀(α) + ln|f|·d₁(α), plus white measurement noise. The correction that makes
it exact is linear in ln f, so the rate-aware model can reach the noise at every step
frequency, learned or not; a single table only at one.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass

import numpy as np
import numpy.typing as npt

from piezo_ilc.service.learning import RateAwareLearner, RateAwareState
from tests.learning.helpers import blended_following_positions

FloatArray = npt.NDArray[np.float64]
Profile = float | Callable[[FloatArray], FloatArray]
BOARD_RATE_HZ = 10_000.0
TWO_PI = 2.0 * np.pi


def periodic(alpha: FloatArray) -> FloatArray:
    """d₀: a few harmonics and a narrow engagement bump [m]."""
    wrapped = np.mod(alpha, TWO_PI)
    bump = 3e-9 * np.exp(-(((wrapped - 3.0) / 0.1) ** 2))  # resolved by 40 harmonics
    return 1.5e-8 * np.sin(alpha + 0.4) + 5e-9 * np.cos(3 * alpha) + bump


def rate_periodic(alpha: FloatArray) -> FloatArray:
    """d₁, the part that grows with ln f [m per unit ln f]."""
    return 1.2e-9 * np.sin(2 * alpha - 0.7) + 0.6e-9 * np.cos(5 * alpha)


@dataclass
class RatePlant:
    """The plant; ``trial`` runs what ``learner`` makes of ``state``."""

    shear_gain: float = 3.15e-9  # 5 % above ĉ
    slope_per_ln_f: float = 0.01  # the step grows 1 % of κ per unit of ln f
    noise_m: float = 1e-9
    step_size: float = 3e-7

    def trial(
        self,
        learner: RateAwareLearner,
        state: RateAwareState,
        f_alpha: Profile,
        duration_s: float,
        seed: int,
        decimation: int = 1,
    ) -> tuple[FloatArray, FloatArray, FloatArray]:
        """(t, α, y) of one trial, simulated at 10 kHz; ``decimation`` > 1 keeps one sample
        per block at a random offset (classic CAN telemetry's dithered 1 kHz)."""
        t = np.arange(round(duration_s * BOARD_RATE_HZ)) / BOARD_RATE_HZ
        f = np.broadcast_to(np.asarray(f_alpha(t) if callable(f_alpha) else f_alpha,
                                       dtype=np.float64), t.shape).copy()
        increments = 0.5 * (f[1:] + f[:-1]) * np.diff(t)
        alpha = 0.2 + TWO_PI * np.concatenate([[0.0], np.cumsum(increments)])
        direction = 1 if f[0] > 0 else -1
        knots = learner.knots(state)
        own = [k for k in knots if (k.frequency_hz > 0) == (direction > 0)]
        source = own or [k for k in knots if (k.frequency_hz > 0) != (direction > 0)]
        source.sort(key=lambda k: abs(k.frequency_hz))
        if source:
            knot_hz = np.array([abs(k.frequency_hz) for k in source])
            volts = np.stack([np.asarray(k.tables.volts) for k in source])
        else:
            knot_hz, volts = np.array([1.0]), np.asarray(learner.nominal.volts)[np.newaxis]
        log_f = np.log(np.abs(f))
        y = blended_following_positions(knot_hz, volts, alpha, f, self.shear_gain)
        y += self.step_size * self.slope_per_ln_f * np.concatenate(
            [[0.0], np.cumsum(0.5 * (log_f[1:] + log_f[:-1]) * np.diff(alpha))]
        )
        y += periodic(alpha) + log_f * rate_periodic(alpha)
        rng = np.random.default_rng(seed)
        y += rng.normal(0.0, self.noise_m, t.shape)
        if decimation > 1:
            blocks = t.shape[0] // decimation
            keep = np.arange(blocks) * decimation + rng.integers(0, decimation, blocks)
            t, alpha, y = t[keep], alpha[keep], y[keep]
        return t, alpha, y
