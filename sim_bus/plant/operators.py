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


def play_mean(
    u: FloatArray, u_previous: float, widths: FloatArray, state: FloatArray
) -> tuple[FloatArray, FloatArray]:
    """Mean output of a bank of play operators, without forming the (m, n) array.

    Same recursion as :func:`play_operators`. On a rising run started from operator
    outputs y0_i, operator i is held at y0_i until the input passes θ_i = y0_i + r_i and
    follows u − r_i afterwards, so with the thresholds sorted the sum over operators is

        Σ_i y_i(u) = k·u − Σ_{engaged} r_i + Σ_{held} y0_i,    k = #{θ_i < u},

    a lookup of k per sample. A falling run is the rising case of −u. All runs are looked
    up in one ``searchsorted`` by offsetting each run's thresholds into its own band.

    Returns
    -------
    mean : ndarray, shape (n,)
        Mean of the operator outputs after each sample.
    state : ndarray, shape (m,)
        Operator outputs after the last sample.
    """
    n = u.shape[0]
    m = widths.size
    step = np.diff(u, prepend=u_previous)
    rising = step >= 0.0
    boundaries = np.flatnonzero(rising[1:] != rising[:-1]) + 1
    if boundaries.size + 1 > max(8.0, n * RUNS_PER_SAMPLE_LIMIT):
        outputs = play_operators(u, u_previous, widths, state)
        mean: FloatArray = outputs.mean(axis=0)
        return mean, outputs[:, -1].copy()
    starts = np.concatenate(([0], boundaries))
    ends = np.concatenate((boundaries, [n])) - 1
    run_count = starts.size
    start_state = np.empty((run_count, m))
    current = np.array(state, dtype=np.float64)
    for index, (start, end) in enumerate(zip(starts.tolist(), ends.tolist(), strict=True)):
        start_state[index] = current
        if rising[start]:
            current = np.maximum(current, u[end] - widths)
        else:
            current = np.minimum(current, u[end] + widths)
    run_rising = rising[starts]
    sign = np.where(run_rising, 1.0, -1.0)
    # Mirror falling runs so that every run is a rising one.
    held = start_state * sign[:, None]
    threshold = held + widths[None, :]
    order = np.argsort(threshold, axis=1)
    threshold = np.take_along_axis(threshold, order, axis=1)
    sorted_width = widths[order]
    sorted_held = np.take_along_axis(held, order, axis=1)
    zero = np.zeros((run_count, 1))
    engaged_width = np.hstack((zero, np.cumsum(sorted_width, axis=1)))
    held_before = np.hstack((zero, np.cumsum(sorted_held, axis=1)))
    held_total = held_before[:, -1]
    # Separate the runs' threshold sets by a band wider than any voltage they hold.
    band = 4.0 * (float(np.max(np.abs(threshold))) + float(np.max(np.abs(u))) + 1.0)
    offset = band * np.arange(run_count)
    if run_count > 1:
        run_marks = np.zeros(n, dtype=np.intp)
        run_marks[boundaries] = 1
        run_of_sample = np.cumsum(run_marks)
    else:
        run_of_sample = np.zeros(n, dtype=np.intp)
    mirrored = u * sign[run_of_sample]
    keys = (threshold + offset[:, None]).ravel()
    engaged = np.searchsorted(keys, mirrored + offset[run_of_sample], side="left")
    engaged -= run_of_sample * m
    total = (
        engaged * mirrored
        - engaged_width[run_of_sample, engaged]
        + held_total[run_of_sample]
        - held_before[run_of_sample, engaged]
    )
    mean = sign[run_of_sample] * total / m
    return mean, current
