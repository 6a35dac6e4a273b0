"""Vectorised clamp recursions: the play (backlash) operator and Coulomb slip share one.

Both the stick/slip of a contact and a play operator obey

    s_n = clamp(s_{n-1}, lo_n, hi_n)            (lo_n <= hi_n)

which looks inherently sequential. It is not: a composition of clamps is a clamp,

    clamp(clamp(x, a, b), c, d) = clamp(x, clamp(a, c, d), clamp(b, c, d)),

so the prefix compositions can be built with a doubling (Hillis–Steele) scan in
⌈log2 n⌉ vectorised passes. Clamping only ever *selects* one of the bounds, so the result
is bit-identical however the sequence is split into chunks.

For play operators driven by a piecewise-monotone input there is a cheaper exact form:
on a run where the input does not decrease the output is max(y_start, u_n − r), on a
falling run min(y_start, u_n + r); only the run end values need a (short) Python loop.
"""

from __future__ import annotations

import numpy as np
import numpy.typing as npt

FloatArray = npt.NDArray[np.float64]

# Above this many monotone runs per sample the run loop would cost more than the scan.
RUNS_PER_SAMPLE_LIMIT = 1.0 / 16.0


def clamp_scan(lo: FloatArray, hi: FloatArray, initial: FloatArray | float) -> FloatArray:
    """Solve ``s_n = clamp(s_{n-1}, lo_n, hi_n)`` along the last axis.

    Parameters
    ----------
    lo, hi : ndarray, shape (..., n)
        Lower and upper bounds, ``lo <= hi`` elementwise.
    initial : ndarray, shape (...,), or float
        The state before the first sample, ``s_{-1}``.

    Returns
    -------
    ndarray, shape (..., n)
        The state after each sample.
    """
    low = np.array(lo, dtype=np.float64, copy=True)
    high = np.array(hi, dtype=np.float64, copy=True)
    n = low.shape[-1]
    shift = 1
    while shift < n:
        # prefix[i] <- prefix[i] ∘ prefix[i - shift]: clamp the earlier bounds into the later.
        earlier_low = low[..., :-shift]
        earlier_high = high[..., :-shift]
        later_low = low[..., shift:]
        later_high = high[..., shift:]
        new_low = np.minimum(np.maximum(earlier_low, later_low), later_high)
        new_high = np.minimum(np.maximum(earlier_high, later_low), later_high)
        low[..., shift:] = new_low
        high[..., shift:] = new_high
        shift *= 2
    start = np.asarray(initial, dtype=np.float64)[..., None]
    result: FloatArray = np.minimum(np.maximum(start, low), high)
    return result


def play_operators(
    u: FloatArray, u_previous: float, widths: FloatArray, state: FloatArray
) -> FloatArray:
    """Outputs of a bank of play operators ``y_n = clamp(y_{n-1}, u_n - r, u_n + r)``.

    Parameters
    ----------
    u : ndarray, shape (n,)
        Input samples [V].
    u_previous : float
        The input sample before ``u[0]`` (sets the direction of the first step).
    widths : ndarray, shape (m,)
        Half-widths r of the operators [V], ``r >= 0``.
    state : ndarray, shape (m,)
        Operator outputs before ``u[0]``.

    Returns
    -------
    ndarray, shape (m, n)
        Operator outputs after each sample.
    """
    n = u.shape[0]
    radius = widths[:, None]
    step = np.diff(u, prepend=u_previous)
    rising = step >= 0.0
    # A run changes where the direction of motion flips (flat steps count as rising).
    boundaries = np.flatnonzero(rising[1:] != rising[:-1]) + 1
    if boundaries.size + 1 > max(8.0, n * RUNS_PER_SAMPLE_LIMIT):
        return clamp_scan(u[None, :] - radius, u[None, :] + radius, state)
    starts = np.concatenate(([0], boundaries))
    ends = np.concatenate((boundaries, [n])) - 1
    run_start_state = np.empty((starts.size, widths.size))
    current = np.array(state, dtype=np.float64)
    for index, (start, end) in enumerate(zip(starts.tolist(), ends.tolist(), strict=True)):
        run_start_state[index] = current
        if rising[start]:
            current = np.maximum(current, u[end] - widths)
        else:
            current = np.minimum(current, u[end] + widths)
    if boundaries.size:
        run_marks = np.zeros(n, dtype=np.intp)
        run_marks[boundaries] = 1
        held = run_start_state[np.cumsum(run_marks)].T
    else:
        held = np.broadcast_to(run_start_state[0][:, None], (widths.size, n))
    rising_output = np.maximum(held, u[None, :] - radius)
    falling_output = np.minimum(held, u[None, :] + radius)
    result: FloatArray = np.where(rising[None, :], rising_output, falling_output)
    return result
