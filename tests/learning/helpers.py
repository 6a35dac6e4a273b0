"""Test plants for the learning core: a kinematic plant that only follows the tables, and
the pure-gain α-domain model of the paper."""

from __future__ import annotations

from collections.abc import Callable
from pathlib import Path

import numpy as np
import numpy.typing as npt
import pytest

from piezo_ilc.service.config_files import SettingsFileError
from piezo_ilc.service.learning import Learner, LearningState, design_matrix
from piezo_ilc.service.learning_config import load_learning_settings

FloatArray = npt.NDArray[np.float64]
TWO_PI = 2.0 * np.pi
SUBSTEPS = 16  # sub-steps per table cell: resolves where a clamp crosses the threshold


def cycle_position(
    volts: FloatArray, shear_gain: float, contact_threshold: float = 0.0
) -> tuple[FloatArray, FloatArray]:
    """Mover position over one cycle of a table-following actuator.

    Tables are interpolated linearly (periodic); the mover moves with the shear tip
    (c·s_k) of the group in contact (the mean when both are). Returns the fine angle grid
    (0 … 2π inclusive) and the position on it, starting at 0.
    """
    length = volts.shape[1]
    fine = np.arange(length * SUBSTEPS + 1) / (length * SUBSTEPS) * TWO_PI
    grid = TWO_PI * np.arange(length + 1) / length
    wrapped = np.concatenate([volts, volts[:, :1]], axis=1)
    sampled = np.stack([np.interp(fine, grid, wrapped[k]) for k in range(4)])
    mid = 0.5 * (fine[1:] + fine[:-1])
    clamps_mid = np.stack([np.interp(mid, grid, wrapped[k]) for k in range(2)])
    contact = clamps_mid >= contact_threshold
    tip_steps = shear_gain * np.diff(sampled[2:], axis=1)  # (2, n)
    carried = np.maximum(contact.sum(axis=0), 1)
    step = (tip_steps * contact).sum(axis=0) / carried
    if not np.all(contact.any(axis=0)):
        raise AssertionError("a phase with no group in contact: the mover would drop")
    return fine, np.concatenate([[0.0], np.cumsum(step)])


def table_following_positions(
    volts: FloatArray,
    alpha: FloatArray,
    shear_gain: float,
    disturbance: Callable[[FloatArray], FloatArray] | None = None,
    contact_threshold: float = 0.0,
) -> FloatArray:
    """Positions [m] at unwrapped ``alpha`` of a plant that only follows ``volts``."""
    fine, position = cycle_position(volts, shear_gain, contact_threshold)
    cycles = np.floor(alpha / TWO_PI)
    y = cycles * position[-1] + np.interp(alpha - cycles * TWO_PI, fine, position)
    if disturbance is not None:
        y = y + disturbance(alpha)
    return y


def pure_gain_positions(
    learner: Learner,
    state: LearningState,
    alpha: FloatArray,
    shear_gain: float,
    disturbance: Callable[[FloatArray], FloatArray],
) -> FloatArray:
    """y = κα + d(α) + c·u(α), u = Φ·θ_u over the applied families (the paper's model)."""
    applied = np.concatenate([np.full(f.size, f.applied) for f in learner.families])
    phi = design_matrix(learner.families, alpha, float(alpha[0]))
    u = phi @ np.where(applied, state.theta_u, 0.0)
    return learner.config.design.step_size * alpha + disturbance(alpha) + shear_gain * u


def step_profile_alpha(
    frequencies_hz: tuple[float, ...],
    segment_s: float,
    rate_hz: float = 10_000.0,
    alpha0: float = 0.0,
) -> tuple[FloatArray, FloatArray]:
    """(t, unwrapped α) of a time-equidistant trial whose f_α steps through ``frequencies_hz``."""
    per_segment = round(segment_s * rate_hz)
    f = np.repeat(np.asarray(frequencies_hz, dtype=np.float64), per_segment)
    t = np.arange(f.shape[0]) / rate_hz
    alpha = alpha0 + TWO_PI * np.concatenate([[0.0], np.cumsum(f[:-1]) / rate_hz])
    return t, alpha


def assert_settings_refused(path: Path, toml_text: str, match: str) -> None:
    """Write ``toml_text`` to ``path`` and check the settings loader refuses it with ``match``."""
    path.write_text(toml_text)
    with pytest.raises(SettingsFileError, match=match):
        load_learning_settings(path)


def blended_following_positions(
    knot_hz: FloatArray,
    knot_volts: FloatArray,
    alpha: FloatArray,
    f_hz: FloatArray,
    shear_gain: float,
    contact_threshold: float = 0.0,
) -> FloatArray:
    """Positions [m] of a plant that follows the board's output sample by sample: the
    blend of the knots' tables by f (``blended_output``); the mover moves with the shear
    of the group in contact (the mean of both during a takeover). Needs fine sampling."""
    from piezo_ilc.service.learning import blended_output

    volts = blended_output(knot_hz, knot_volts, alpha, f_hz)
    contact = volts[:2] >= contact_threshold
    steps = np.diff(volts[2:], axis=1, prepend=volts[2:, :1])
    carried = np.maximum(contact.sum(axis=0), 1)
    moved = (steps * contact).sum(axis=0) / carried
    position: FloatArray = shear_gain * np.cumsum(moved)
    return position
