"""Hysteresis inverse-model feed-forward for the shear waveforms (the Fig. 13 comparison).

The model is a Prandtl–Ishlinskii operator on the shear voltage,

    H[u] = (1 − f)·u + f·mean_i P_{r_i}[u],     P_r the play operator of half-width r,

which is rate independent, so for a periodic table the periodic steady-state response is
itself a table. The feed-forward replaces each shear table s(α) by u(α) with H[u] = s,
found by the fixed-point iteration u ← u + (s − H[u]): H has slopes in [1 − f, 1], so
every sweep shrinks the residual by at least the factor f < 1.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from piezo_ilc.service.experiments.errors import MethodConfigError
from piezo_ilc.service.experiments.methods import CompensationMethod
from piezo_ilc.service.experiments.trial import SHEAR_CHANNELS, Command, FloatArray, TrialData
from piezo_ilc.sim_bus.plant import ActuatorParams

INVERSE_TOLERANCE_V = 1e-6  # far below one DAC code (250 V / 32767 ≈ 7.6 mV)
INVERSE_MAX_SWEEPS = 60  # f ≤ 0.8 reaches the tolerance from 250 V well within this


@dataclass(frozen=True)
class HysteresisModel:
    """Prandtl–Ishlinskii model of one shear element, in volts of equivalent strain.

    Attributes
    ----------
    fraction : f, the weight of the play operators (0 ≤ f < 1).
    widths_volts : half-widths r_i of the play operators [V].
    """

    fraction: float
    widths_volts: tuple[float, ...]

    def __post_init__(self) -> None:
        if not (math.isfinite(self.fraction) and 0.0 <= self.fraction < 1.0):
            raise MethodConfigError(f"hysteresis fraction must be in [0, 1), got {self.fraction}")
        if not self.widths_volts or not all(
            math.isfinite(r) and r >= 0.0 for r in self.widths_volts
        ):
            raise MethodConfigError(f"play widths must be finite and >= 0: {self.widths_volts}")

    @classmethod
    def simple_for(cls, params: ActuatorParams) -> HysteresisModel:
        """A deliberately simple model of an actuator: its hysteresis fraction and one play
        operator of the mean width (the actuator itself has several widths)."""
        count = params.hysteresis_operators
        mean_width = params.hysteresis_max_width_v * (count + 1) / (2 * count)
        fraction = params.hysteresis_fraction if params.hysteresis_model != "none" else 0.0
        return cls(fraction, (mean_width,))

    def periodic_response(self, cycle: FloatArray) -> FloatArray:
        """Steady-state H[u] over one period of a periodic input ``cycle`` (L,) [V].

        One full period drives every play operator through the input's maximum and
        minimum, which erases its memory; the second period is the periodic response.
        """
        widths = np.asarray(self.widths_volts)
        state = np.clip(0.0, cycle[0] - widths, cycle[0] + widths)
        plays = np.empty((cycle.size, widths.size))
        for sweep in range(2):
            for k, value in enumerate(cycle.tolist()):
                state = np.minimum(np.maximum(state, value - widths), value + widths)
                if sweep == 1:
                    plays[k] = state
        response: FloatArray = (1.0 - self.fraction) * cycle + self.fraction * plays.mean(axis=1)
        return response

    def inverse(self, target: FloatArray) -> FloatArray:
        """Periodic input u (L,) with ``periodic_response(u) ≈ target`` [V]."""
        if not np.all(np.isfinite(target)):
            raise MethodConfigError("hysteresis inverse target contains NaN or infinity")
        if self.fraction == 0.0:
            return target.copy()
        u = target.copy()
        for _ in range(INVERSE_MAX_SWEEPS):
            residual = target - self.periodic_response(u)
            u = u + residual
            if float(np.max(np.abs(residual))) < INVERSE_TOLERANCE_V:
                break
        return u


class HysteresisFeedForward:
    """Wraps a method: its shear tables go through the inverse hysteresis model.

    The wrapped method learns from the trials as usual; it never sees the pre-compensated
    tables, so the learned correction is what the feed-forward leaves over.
    """

    def __init__(self, inner: CompensationMethod, model: HysteresisModel) -> None:
        self._inner = inner
        self._model = model
        self._cache_key: bytes | None = None
        self._cache: FloatArray | None = None

    @property
    def name(self) -> str:
        return f"{self._inner.name}+hysteresis-FF"

    def precompensate(self, tables_volts: FloatArray) -> FloatArray:
        """Tables with both shear rows replaced by their inverse-model inputs."""
        key = tables_volts.tobytes()
        if key != self._cache_key or self._cache is None:
            compensated = tables_volts.copy()
            for channel in SHEAR_CHANNELS:
                compensated[channel] = self._model.inverse(tables_volts[channel])
            self._cache_key, self._cache = key, compensated
        return self._cache.copy()

    def command(self, sample_count: int) -> Command:
        inner = self._inner.command(sample_count)
        return Command(self.precompensate(inner.tables_volts), inner.shear_offset_volts)

    def learn(self, trial: TrialData) -> None:
        self._inner.learn(trial)
