"""Waveform lookup tables: sampled c1 c2 s1 s2, contact masks and DAC quantisation."""

from __future__ import annotations

import math
import zlib
from dataclasses import dataclass, field

import numpy as np
import numpy.typing as npt

from piezo_ilc.drivers.protocol.constants import DAC_CODE_MAX, DAC_FULL_SCALE_V
from piezo_ilc.service.learning.delta import delta_functions
from piezo_ilc.service.learning.design import TWO_PI, WaveformDesign
from piezo_ilc.service.learning.errors import DesignError

FloatArray = npt.NDArray[np.float64]
BoolArray = npt.NDArray[np.bool_]
Int16Array = npt.NDArray[np.int16]

DAC_FULL_SCALE = DAC_CODE_MAX  # symmetric int16 range: code = round(V / 250 V · 32767)
MIN_TABLE_LENGTH = 256
MAX_TABLE_LENGTH = 4096
CHANNELS = ("c1", "c2", "s1", "s2")


def check_table_length(length: int) -> None:
    """Raise DesignError unless ``length`` is a power of two in 256…4096."""
    if (
        not isinstance(length, int)
        or isinstance(length, bool)
        or length < MIN_TABLE_LENGTH
        or length > MAX_TABLE_LENGTH
        or length & (length - 1)
    ):
        raise DesignError(f"table length must be a power of two in 256…4096, got {length!r}")


def table_angles(length: int) -> FloatArray:
    """α_i = 2π·i/L for i = 0…L−1."""
    return TWO_PI * np.arange(length, dtype=np.float64) / length


def _readonly(array: npt.NDArray[np.generic]) -> None:
    array.flags.writeable = False


@dataclass(frozen=True, eq=False)
class WaveformTables:
    """Sampled waveforms: ``volts`` (4, L) in channel order c1 c2 s1 s2 [V].

    ``contact`` (2, L) marks where each group's clamp is at or above the contact threshold.
    Construction validates shape, finiteness and the voltage range; arrays are read-only.
    """

    volts: FloatArray
    voltage_max: float = 250.0
    contact_threshold: float = 0.0
    contact: BoolArray = field(init=False)

    def __post_init__(self) -> None:
        volts = np.array(self.volts, dtype=np.float64)
        if volts.ndim != 2 or volts.shape[0] != 4:
            raise DesignError(f"tables must have shape (4, L), got {volts.shape}")
        check_table_length(int(volts.shape[1]))
        if not np.all(np.isfinite(volts)):
            raise DesignError("tables contain NaN or infinite voltages")
        if not (math.isfinite(self.voltage_max) and self.voltage_max > 0.0):
            raise DesignError(f"voltage_max must be finite and > 0, got {self.voltage_max}")
        peak = float(np.max(np.abs(volts)))
        if peak > self.voltage_max:
            raise DesignError(f"tables reach {peak:.3f} V, outside ±{self.voltage_max} V")
        contact = volts[:2] >= self.contact_threshold
        _readonly(volts)
        _readonly(contact)
        object.__setattr__(self, "volts", volts)
        object.__setattr__(self, "contact", contact)

    @property
    def length(self) -> int:
        """Number of table entries L."""
        return int(self.volts.shape[1])

    @property
    def alpha(self) -> FloatArray:
        """Entry angles α_i = 2π·i/L [rad]."""
        return table_angles(self.length)

    def to_dac_codes(self) -> Int16Array:
        """Signed 16-bit DAC codes, (4, L): round(V / DAC_FULL_SCALE_V · 32767), the board's
        own scaling (``voltage_max`` is the range the tables keep to, at most that)."""
        codes = np.rint(self.volts / DAC_FULL_SCALE_V * DAC_FULL_SCALE)
        return np.clip(codes, -DAC_FULL_SCALE, DAC_FULL_SCALE).astype(np.int16)

    @classmethod
    def from_dac_codes(
        cls,
        codes: npt.ArrayLike,
        voltage_max: float = 250.0,
        contact_threshold: float = 0.0,
    ) -> WaveformTables:
        """Tables from DAC codes (4, L) at the board's scaling; −32768 is refused (outside
        the symmetric range), and so are codes beyond ``voltage_max``."""
        raw = np.asarray(codes)
        if raw.dtype.kind not in "iu":
            raise DesignError(f"DAC codes must be integers, got dtype {raw.dtype}")
        if raw.size and (int(raw.min()) < -DAC_FULL_SCALE or int(raw.max()) > DAC_FULL_SCALE):
            raise DesignError("DAC codes outside −32767…32767")
        volts = raw.astype(np.float64) / DAC_FULL_SCALE * DAC_FULL_SCALE_V
        return cls(volts, voltage_max=voltage_max, contact_threshold=contact_threshold)

    def crc32(self) -> int:
        """zlib.crc32 of the DAC codes as little-endian int16, channel after channel."""
        return zlib.crc32(np.ascontiguousarray(self.to_dac_codes(), dtype="<i2").tobytes())

    def quantised(self) -> WaveformTables:
        """These tables after a round trip through the DAC codes."""
        return WaveformTables.from_dac_codes(
            self.to_dac_codes(), self.voltage_max, self.contact_threshold
        )


def clamp_waveform(alpha: FloatArray, design: WaveformDesign, group: int) -> FloatArray:
    """Clamp voltage of ``group`` [V]: raised-cosine swings crossing the threshold exactly
    at the contact-window boundaries."""
    start, end = design.contact_window(group)
    contact_length = end - start
    # d: distance past the contact window's end, measured into the lifted phase;
    # negative inside the contact window (distance to its nearer boundary).
    offset = np.mod(alpha - start, TWO_PI)  # 0 at contact start
    inside = offset <= contact_length
    d_inside = -np.minimum(offset, contact_length - offset)
    d_lifted = np.minimum(offset - contact_length, TWO_PI - offset)
    d = np.where(inside, d_inside, d_lifted)
    width = design.clamp_transition
    x = np.clip((d + design.clamp_crossing_fraction * width) / width, 0.0, 1.0)
    ramp = 0.5 * (1.0 + np.cos(np.pi * x))
    return design.clamp_lifted + (design.clamp_clamped - design.clamp_lifted) * ramp


def nominal_volts(alpha: FloatArray, design: WaveformDesign) -> FloatArray:
    """Continuous nominal waveforms at ``alpha``, shape (4, N): c1 c2 s1 s2 [V]."""
    shears = design.step_size / design.shear_gain * delta_functions(alpha, design)
    clamps = np.stack([clamp_waveform(alpha, design, 0), clamp_waveform(alpha, design, 1)])
    return np.concatenate([clamps, shears])


def nominal_tables(
    design: WaveformDesign | None = None, table_length: int = 1024
) -> WaveformTables:
    """Nominal walking tables: ĉ·ds_k/dα = κ wherever group k is in contact.

    Raises
    ------
    DesignError
        For a bad table length, or a shear guard shorter than one table entry (a table
        cell straddling a contact boundary would then not be exactly linear).
    """
    design = design if design is not None else WaveformDesign()
    check_table_length(table_length)
    if design.shear_guard < TWO_PI / table_length:
        raise DesignError(
            f"shear guard {design.shear_guard:.4f} rad is shorter than one table entry "
            f"({TWO_PI / table_length:.4f} rad) at L = {table_length}"
        )
    volts = nominal_volts(table_angles(table_length), design)
    return WaveformTables(volts, design.voltage_max, design.contact_threshold)
