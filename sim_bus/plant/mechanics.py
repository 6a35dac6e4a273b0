"""Quasi-static contact mechanics of the two groups: stick, Coulomb slip, takeover.

A group whose (lagged) clamp voltage is at or above the contact threshold touches the
mover. Its normal force grows with the clamp voltage above the threshold (plus a small
preload), and its tangential contact stiffness k_g is proportional to that force. The
contact behaves as a tangential spring between the tip and the mover whose rest point is
the tip position plus an *anchor offset* b_g, fixed at touch-down (mover − tip + the
engagement offset) and changed only by slip.

The mover mass is negligible at 1–21 Hz, so the mover sits where the spring forces
balance, the stiffness-weighted position of the anchors:

    x = (k1·(tip1 + b1) + k2·(tip2 + b2)) / (k1 + k2).

Coulomb friction bounds each contact force by μ·N_g; because k_g ∝ N_g this is a bound
on the spring deflection, |d_g| ≤ d_slip = μ/k_t, the same for both contacts. The two
forces are equal and opposite, so the softer contact (smaller N) reaches its limit first
and slips. In terms of the relative deflection D = (tip1 − tip2) + (b1 − b2) the stick
condition is |D| ≤ d_slip·(k1 + k2)/max(k1, k2): a clamp recursion on s = b1 − b2,
solved vectorised by :func:`clamp_scan`; the change of s is booked on the softer anchor.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import numpy.typing as npt

from piezo_ilc.sim_bus.plant.operators import clamp_scan
from piezo_ilc.sim_bus.plant.params import ActuatorParams

FloatArray = npt.NDArray[np.float64]


@dataclass(frozen=True)
class ContactState:
    """Contact state carried between chunks."""

    in_contact: tuple[bool, bool]
    anchor_offset: FloatArray  # (2,) b_g [m], meaningful only while in contact
    mover_position: float  # [m]
    # tips [m] and clamp voltages above the threshold [V] at the last sample (None before
    # the first): a touch-down in the first sample of the next chunk interpolates from them
    last_tip: FloatArray | None = None
    last_clamp_above: FloatArray | None = None


def contact_mechanics(
    tip: FloatArray,
    clamp_volts: FloatArray,
    state: ContactState,
    params: ActuatorParams,
    slip_scale: FloatArray | None = None,
) -> tuple[FloatArray, ContactState]:
    """Mover position for tip trajectories and clamp voltages.

    Parameters
    ----------
    tip : ndarray, shape (2, n)
        Tangential tip position of group 1 and group 2 [m].
    clamp_volts : ndarray, shape (2, n)
        Clamp voltages after the amplifier [V]; contact where ``>= contact_threshold_v``.
    state : ContactState
        State after the previous sample.
    params : ActuatorParams
        Threshold, preload, engagement offsets and slip deflection.
    slip_scale : ndarray, shape (n,), optional
        Factor on the slip deflection per sample (a drifting friction); None: 1.

    Returns
    -------
    position : ndarray, shape (n,)
        Mover position after each sample [m].
    state : ContactState
        State after the last sample.
    """
    n = tip.shape[1]
    above = clamp_volts - params.contact_threshold_v
    contact = above >= 0.0
    code = contact[0].astype(np.int8) + 2 * contact[1].astype(np.int8)
    boundaries = np.flatnonzero(code[1:] != code[:-1]) + 1
    starts = np.concatenate(([0], boundaries)).tolist()
    ends = [*boundaries.tolist(), n]
    offsets = (params.engagement_offset_group1_m, params.engagement_offset_group2_m)
    anchor = np.array(state.anchor_offset, dtype=np.float64)
    was_in_contact = list(state.in_contact)
    mover = state.mover_position
    position = np.empty(n)
    last_tip = tip[:, 0] if state.last_tip is None else state.last_tip
    last_above = above[:, 0] if state.last_clamp_above is None else state.last_clamp_above
    for start, end in zip(starts, ends, strict=True):
        run_code = int(code[start])
        touching = [bool(run_code & 1), bool(run_code & 2)]
        for group in (0, 1):
            if touching[group] and not was_in_contact[group]:
                # Touch-down: the spring rest point is where the mover is now (carried on by
                # the other group if that one stays in contact), shifted by the tangential
                # offset with which the tip lands.
                other = 1 - group
                here = mover
                if touching[other] and was_in_contact[other]:
                    here = float(tip[other, start] + anchor[other])
                # The clamp crossed the threshold between the previous sample and this
                # one; landing at the sample instead would book the tips' relative motion
                # over that fraction of a sample into the anchor, an offset that the mover
                # then carries for ever (a beat pattern in time at high f_α).
                tip_before = tip[group, start - 1] if start > 0 else last_tip[group]
                above_before = above[group, start - 1] if start > 0 else last_above[group]
                rise = float(above[group, start] - above_before)
                late = float(above[group, start]) / rise if rise > 0.0 else 0.0
                late = min(max(late, 0.0), 1.0)  # fraction of the interval after landing
                tip_at_landing = tip[group, start] - late * (tip[group, start] - tip_before)
                mover_at_landing = here - late * (here - mover)
                anchor[group] = mover_at_landing - tip_at_landing + offsets[group]
        segment = slice(start, end)
        if not touching[0] and not touching[1]:
            position[segment] = mover
        elif touching[0] != touching[1]:
            group = 0 if touching[0] else 1
            position[segment] = tip[group, segment] + anchor[group]
        else:
            scale = None if slip_scale is None else slip_scale[segment]
            position[segment] = _takeover(
                tip[:, segment], above[:, segment], anchor, params, scale
            )
        mover = float(position[end - 1])
        was_in_contact = touching
    new_state = ContactState(
        in_contact=(was_in_contact[0], was_in_contact[1]),
        anchor_offset=anchor,
        mover_position=mover,
        last_tip=tip[:, -1].copy(),
        last_clamp_above=above[:, -1].copy(),
    )
    return position, new_state


def _takeover(
    tip: FloatArray,
    above: FloatArray,
    anchor: FloatArray,
    params: ActuatorParams,
    slip_scale: FloatArray | None,
) -> FloatArray:
    """Both groups in contact: stiffness-weighted position with stick/slip.

    ``anchor`` (2,) is updated in place to the anchor offsets after the last sample.
    """
    stiffness = above + params.contact_preload_v  # ∝ normal force; the factor cancels
    total = stiffness[0] + stiffness[1]
    spread = tip[0] - tip[1]
    relative = spread + (anchor[0] - anchor[1])
    limit = params.slip_deflection_m * total / np.maximum(stiffness[0], stiffness[1])
    if slip_scale is not None:
        limit = limit * slip_scale
    if np.all(np.abs(relative) <= limit):
        b1 = np.full(tip.shape[1], anchor[0])
        b2 = np.full(tip.shape[1], anchor[1])
    else:
        initial = anchor[0] - anchor[1]
        difference = clamp_scan(-limit - spread, limit - spread, initial)
        change = np.diff(difference, prepend=initial)
        group2_softer = stiffness[1] < stiffness[0]
        b1 = anchor[0] + np.cumsum(np.where(group2_softer, 0.0, change))
        b2 = anchor[1] - np.cumsum(np.where(group2_softer, change, 0.0))
    anchor[0] = b1[-1]
    anchor[1] = b2[-1]
    weighted: FloatArray = (stiffness[0] * (tip[0] + b1) + stiffness[1] * (tip[1] + b2)) / total
    return weighted
