"""Walking-waveform design: the four phases of a commutation cycle and their geometry.

One cycle α ∈ [0, 2π) is laid out as

    A [0, π − T)        group 1 carries, group 2 lifted (its shear resets)
    B [π − T, π)        takeover, both groups in contact
    C [π, 2π − T)       group 2 carries, group 1 lifted
    D [2π − T, 2π)      takeover back, both in contact

with T = 2π·takeover_fraction. Group 2 is group 1 shifted by π. Each shear is linear in α
with slope κ/ĉ over its *linear window* (its contact window widened by a guard on both
sides, so a table cell that straddles a contact boundary is still exactly linear) and
retracts smoothly (cubic Hermite, continuous first derivative) over the rest of the cycle.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

from piezo_ilc.service.learning.errors import DesignError

TWO_PI = 2.0 * math.pi

DEFAULT_STEP_SIZE = 3e-7  # κ [m/rad], the experiment's value (one cycle ≈ 1.885 µm)
DEFAULT_SHEAR_GAIN = 3e-9  # ĉ [m/V]
DEFAULT_VOLTAGE_MAX = 250.0  # amplifier input range ±250 V


@dataclass(frozen=True)
class WaveformDesign:
    """Parameters of the nominal walking waveforms (SI units: m/rad, m/V, V).

    Fractions are of one cycle (2π). ``takeover_fraction`` is the width of each of the two
    takeovers, ``clamp_transition_fraction`` the width of one clamp swing (raised cosine)
    and ``shear_guard_fraction`` how far each shear stays linear beyond its contact window.
    """

    step_size: float = DEFAULT_STEP_SIZE
    shear_gain: float = DEFAULT_SHEAR_GAIN
    voltage_max: float = DEFAULT_VOLTAGE_MAX
    contact_threshold: float = 0.0
    clamp_clamped: float = 200.0
    clamp_lifted: float = -200.0
    takeover_fraction: float = 0.05
    clamp_transition_fraction: float = 0.04
    shear_guard_fraction: float = 0.01

    def __post_init__(self) -> None:
        for name in (
            "step_size",
            "shear_gain",
            "voltage_max",
            "contact_threshold",
            "clamp_clamped",
            "clamp_lifted",
            "takeover_fraction",
            "clamp_transition_fraction",
            "shear_guard_fraction",
        ):
            value = getattr(self, name)
            if not (isinstance(value, int | float) and math.isfinite(value)):
                raise DesignError(f"{name} must be a finite number, got {value!r}")
        if self.step_size <= 0.0 or self.shear_gain <= 0.0 or self.voltage_max <= 0.0:
            raise DesignError("step_size, shear_gain and voltage_max must be > 0")
        if not self.clamp_lifted < self.contact_threshold <= self.clamp_clamped:
            raise DesignError(
                "clamp levels must straddle the contact threshold: need clamp_lifted "
                f"({self.clamp_lifted} V) < contact_threshold ({self.contact_threshold} V) "
                f"<= clamp_clamped ({self.clamp_clamped} V)"
            )
        if max(abs(self.clamp_clamped), abs(self.clamp_lifted)) > self.voltage_max:
            raise DesignError(f"clamp levels exceed the voltage range ±{self.voltage_max} V")
        if not 0.0 < self.takeover_fraction < 0.25:
            raise DesignError(
                f"takeover_fraction must be in (0, 0.25), got {self.takeover_fraction}"
            )
        if self.clamp_transition_fraction <= 0.0 or self.shear_guard_fraction <= 0.0:
            raise DesignError("clamp_transition_fraction and shear_guard_fraction must be > 0")
        lifted = math.pi - self.takeover
        cross = self.clamp_crossing_fraction
        if 2.0 * (1.0 - cross) * self.clamp_transition > lifted:
            raise DesignError(
                "clamp swings do not fit in the lifted phase: 2·(1−x*)·transition "
                f"= {2.0 * (1.0 - cross) * self.clamp_transition:.4f} rad > {lifted:.4f} rad"
            )
        if 2.0 * cross * self.clamp_transition > math.pi + self.takeover:
            raise DesignError("clamp swings do not fit in the contact phase: transition too wide")
        if self.retraction_length <= 0.0:
            raise DesignError("takeover and shear guard leave no room for the shear retraction")
        peak = self.step_size / self.shear_gain * self.shear_peak_unit
        if peak > self.voltage_max:
            raise DesignError(
                f"nominal shear peak {peak:.1f} V exceeds the voltage range ±{self.voltage_max} V "
                "(reduce step_size/shear_gain or the takeover fraction)"
            )

    @property
    def takeover(self) -> float:
        """Width T of one takeover [rad]."""
        return TWO_PI * self.takeover_fraction

    @property
    def clamp_transition(self) -> float:
        """Width of one clamp swing [rad]."""
        return TWO_PI * self.clamp_transition_fraction

    @property
    def shear_guard(self) -> float:
        """Extra linear length of a shear beyond each end of its contact window [rad]."""
        return TWO_PI * self.shear_guard_fraction

    @property
    def clamp_crossing_fraction(self) -> float:
        """Where in a clamp swing (0…1) the raised cosine crosses the contact threshold."""
        rho = (self.contact_threshold - self.clamp_lifted) / (
            self.clamp_clamped - self.clamp_lifted
        )
        return math.acos(2.0 * rho - 1.0) / math.pi

    @property
    def linear_half_length(self) -> float:
        """Half the length of a shear's linear window [rad]: (π + T + 2·guard)/2."""
        return 0.5 * (math.pi + self.takeover + 2.0 * self.shear_guard)

    @property
    def retraction_length(self) -> float:
        """Length of a shear's retraction [rad]: π − T − 2·guard."""
        return math.pi - self.takeover - 2.0 * self.shear_guard

    @property
    def shear_peak_unit(self) -> float:
        """Peak |δ| of the unit-slope carry profile (includes the Hermite overshoot) [rad]."""
        h, r = self.linear_half_length, self.retraction_length
        # p'(s) = (12h + 6r)(s² − s) + r vanishes where s(1 − s) = r / (12h + 6r).
        s = 0.5 - math.sqrt(0.25 - r / (12.0 * h + 6.0 * r))
        return h * (4 * s**3 - 6 * s**2 + 1) + r * (2 * s**3 - 3 * s**2 + s)

    def contact_window(self, group: int) -> tuple[float, float]:
        """Start and end [rad] of group ``group``'s (0 or 1) contact window, unwrapped."""
        shift = math.pi * group
        return (-self.takeover + shift, math.pi + shift)

    def linear_center(self, group: int) -> float:
        """Centre [rad] of group ``group``'s contact (and linear) window."""
        start, end = self.contact_window(group)
        return 0.5 * (start + end)
