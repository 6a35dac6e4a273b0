"""The vectorised clamp recursions agree with the plain sequential definition."""

from __future__ import annotations

import numpy as np
from hypothesis import given, settings
from hypothesis import strategies as st
from numpy.testing import assert_allclose, assert_array_equal

from piezo_ilc.sim_bus.plant.operators import clamp_scan, play_mean, play_operators


def sequential_clamp(lo: np.ndarray, hi: np.ndarray, initial: float) -> np.ndarray:
    out = np.empty_like(lo)
    state = initial
    for i in range(lo.size):
        state = min(max(state, lo[i]), hi[i])
        out[i] = state
    return out


@settings(max_examples=60, deadline=None)
@given(
    centre=st.lists(st.floats(-50, 50), min_size=1, max_size=300),
    width=st.floats(0.0, 20.0),
    initial=st.floats(-100, 100),
)
def test_clamp_scan_matches_the_loop(centre: list[float], width: float, initial: float) -> None:
    c = np.array(centre)
    widths = np.abs(np.sin(np.arange(c.size))) * width  # varying band widths
    lo, hi = c - widths, c + widths
    assert_array_equal(clamp_scan(lo, hi, initial), sequential_clamp(lo, hi, initial))


@settings(max_examples=40, deadline=None)
@given(
    samples=st.lists(st.floats(-200, 200), min_size=1, max_size=400),
    previous=st.floats(-200, 200),
)
def test_play_operators_match_the_loop(samples: list[float], previous: float) -> None:
    u = np.array(samples)
    widths = np.array([0.0, 3.0, 17.5, 40.0])
    state = np.clip(np.array([previous, previous - 2.0, previous + 10.0, 0.0]),
                    previous - widths, previous + widths)
    got = play_operators(u, previous, widths, state)
    for row, r in enumerate(widths):
        assert_array_equal(got[row], sequential_clamp(u - r, u + r, float(state[row])))


def test_play_operators_on_smooth_input_use_runs_and_stay_exact() -> None:
    # A slow triangle-like drive has few monotone runs (the cheap path).
    t = np.linspace(0.0, 4.0, 5000)
    u = 150.0 * np.sin(2.0 * np.pi * t) + 5.0 * np.sin(2.0 * np.pi * 7.0 * t)
    widths = np.linspace(5.0, 40.0, 6)
    state = np.zeros(6)
    got = play_operators(u, 0.0, widths, state)
    for row, r in enumerate(widths):
        assert_array_equal(got[row], sequential_clamp(u - r, u + r, 0.0))


@settings(max_examples=60, deadline=None)
@given(
    steps=st.lists(st.floats(-30, 30), min_size=1, max_size=300),
    previous=st.floats(-100, 100),
    start=st.lists(st.floats(-40, 40), min_size=5, max_size=5),
)
def test_play_mean_matches_the_operator_bank(
    steps: list[float], previous: float, start: list[float]
) -> None:
    u = previous + np.cumsum(steps)
    widths = np.array([0.0, 2.0, 9.0, 21.0, 40.0])
    state = np.clip(np.array(start) + previous, previous - widths, previous + widths)
    bank = play_operators(u, previous, widths, state)
    mean, final = play_mean(u, previous, widths, state)
    assert_allclose(mean, bank.mean(axis=0), rtol=0, atol=1e-10)
    assert_array_equal(final, bank[:, -1])
