"""The board's output between tables held at knot frequencies, for any number of knots.

The board blends the tables of the two knots around |f_α| linearly in ln|f_α|
(``piezo_ilc.drivers.protocol.tables.blend_weight``) and runs the outermost knot's table
beyond the outermost knots. With the knots of one direction f_1 < … < f_K that is a
partition of unity of hat functions in ln|f_α|: :func:`knot_weights`. The learner, the
offline simulation of the board (:func:`blended_output`) and ``tables_at`` all use it, so
what is measured offline is what the board does.
"""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np
import numpy.typing as npt

from piezo_ilc.drivers.protocol.tables import blend_weight, sample_tables

FloatArray = npt.NDArray[np.float64]


def knot_weights(knot_hz: Sequence[float] | FloatArray, f_hz: npt.ArrayLike) -> FloatArray:
    """Weight of each knot's table in the board's output at step frequencies ``f_hz``.

    Parameters
    ----------
    knot_hz : sequence of float
        Knot frequencies of one direction [Hz], strictly increasing, > 0.
    f_hz : array_like, shape (N,)
        Step frequencies [Hz] (their magnitude is used, as the board does).

    Returns
    -------
    ndarray, shape (N, K)
        Rows sum to 1; at most two adjacent knots are non-zero per row.
    """
    knots = np.asarray(knot_hz, dtype=np.float64)
    f = np.abs(np.atleast_1d(np.asarray(f_hz, dtype=np.float64)))
    if knots.ndim != 1 or knots.shape[0] == 0:
        raise ValueError("need at least one knot")
    if np.any(knots <= 0.0) or np.any(np.diff(knots) <= 0.0):
        raise ValueError(f"knot frequencies must be > 0 and increasing, got {knots}")
    weights = np.zeros((f.shape[0], knots.shape[0]))
    below = f <= knots[0]
    above = f >= knots[-1]
    weights[below, 0] = 1.0
    weights[above & ~below, -1] = 1.0
    inside = ~(below | above)
    if np.any(inside):
        bracket = np.searchsorted(knots, f[inside], side="right") - 1  # knots[b] < f < knots[b+1]
        rows = np.flatnonzero(inside)
        for b in np.unique(bracket):
            chosen = rows[bracket == b]
            high = blend_weight(f[chosen], float(knots[b]), float(knots[b + 1]))
            weights[chosen, b] = 1.0 - high
            weights[chosen, b + 1] = high
    return weights


def blended_output(
    knot_hz: Sequence[float] | FloatArray,
    knot_tables: npt.ArrayLike,
    alpha: npt.ArrayLike,
    f_hz: npt.ArrayLike,
) -> FloatArray:
    """The board's output channels at (α_k, f_k): Σ_j w_j(f_k)·T_j(α_k).

    Parameters
    ----------
    knot_hz : (K,) knot frequencies of the direction in use [Hz], increasing.
    knot_tables : (K, C, L) tables of the knots (volts or codes).
    alpha : (N,) commutation angles [rad].
    f_hz : (N,) step frequencies [Hz].

    Returns
    -------
    ndarray, shape (C, N)
    """
    tables = np.asarray(knot_tables, dtype=np.float64)
    a = np.asarray(alpha, dtype=np.float64)
    weights = knot_weights(knot_hz, f_hz)
    if tables.ndim != 3 or tables.shape[0] != weights.shape[1]:
        raise ValueError(
            f"need one (C, L) table per knot: {weights.shape[1]} knots, tables {tables.shape}"
        )
    out = np.zeros((tables.shape[1], a.shape[0]))
    for j in range(tables.shape[0]):
        rows = np.flatnonzero(weights[:, j] > 0.0)
        if rows.size:
            out[:, rows] += weights[rows, j] * sample_tables(tables[j], a[rows])
    return out
