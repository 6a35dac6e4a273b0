"""δ functions: periodic stand-ins for non-periodic basis terms, one per shear group.

A non-periodic term such as φ(α) = α cannot be added to a periodic waveform. Its stand-in
δ_k for group k has the slope of φ wherever group k is in contact (so the carried mover
sees φ's slope), and retracts with a cubic Hermite segment while the group is lifted, so
that δ_k is 2π-periodic with a continuous first derivative. The nominal shear waveforms are
the same profile scaled by κ/ĉ.
"""

from __future__ import annotations

import numpy as np
import numpy.typing as npt

from piezo_ilc.service.learning.design import TWO_PI, WaveformDesign

FloatArray = npt.NDArray[np.float64]


def _offsets(alpha: FloatArray, design: WaveformDesign, group: int) -> FloatArray:
    """α relative to the centre of the group's linear window, wrapped into [−π, π)."""
    centre = design.linear_center(group)
    return np.mod(alpha - centre + np.pi, TWO_PI) - np.pi


def _retraction_coordinate(x: FloatArray, design: WaveformDesign) -> FloatArray:
    """Position s ∈ [0, 1] along the retraction for offsets outside the linear window."""
    h = design.linear_half_length
    travelled = np.where(x > h, x - h, x + TWO_PI - h)
    return np.clip(travelled / design.retraction_length, 0.0, 1.0)


def unit_delta(alpha: npt.ArrayLike, design: WaveformDesign, group: int) -> FloatArray:
    r"""δ_k of the unit slope φ(α) = α for shear group ``group`` (0 or 1).

    Parameters
    ----------
    alpha : array_like
        Commutation angles [rad], wrapped or not.
    design : WaveformDesign
        Supplies the contact and linear windows.
    group : int
        0 for group 1, 1 for group 2 (shifted by π).

    Returns
    -------
    ndarray
        δ_k(α) [rad]: α − α_centre on the linear window, and on the retraction
        :math:`p(s) = h(4s^3 - 6s^2 + 1) + R(2s^3 - 3s^2 + s)`, the cubic Hermite from
        +h to −h with unit end slopes (h half the linear length, R the retraction length).
    """
    a = np.asarray(alpha, dtype=np.float64)
    x = _offsets(a, design, group)
    h, r = design.linear_half_length, design.retraction_length
    s = _retraction_coordinate(x, design)
    retract = h * (4 * s**3 - 6 * s**2 + 1) + r * (2 * s**3 - 3 * s**2 + s)
    return np.where(np.abs(x) <= h, x, retract)


def unit_delta_slope(alpha: npt.ArrayLike, design: WaveformDesign, group: int) -> FloatArray:
    """dδ_k/dα of :func:`unit_delta`: 1 on the linear window, the Hermite slope elsewhere."""
    a = np.asarray(alpha, dtype=np.float64)
    x = _offsets(a, design, group)
    h, r = design.linear_half_length, design.retraction_length
    s = _retraction_coordinate(x, design)
    retract = ((12.0 * h + 6.0 * r) * (s**2 - s) + r) / r
    return np.where(np.abs(x) <= h, 1.0, retract)


def delta_functions(alpha: npt.ArrayLike, design: WaveformDesign) -> FloatArray:
    """Both groups' unit δ functions, shape (2, N)."""
    return np.stack([unit_delta(alpha, design, 0), unit_delta(alpha, design, 1)])
