"""δ functions: C¹, periodic, and the basis slope wherever the group carries."""

from __future__ import annotations

import numpy as np
from hypothesis import given, settings
from hypothesis import strategies as st

from piezo_ilc.service.learning import (
    SlopeBasis,
    WaveformDesign,
    delta_functions,
    nominal_tables,
    unit_delta,
    unit_delta_slope,
)

TWO_PI = 2 * np.pi


def _designs() -> st.SearchStrategy[WaveformDesign]:
    return st.builds(
        WaveformDesign,
        takeover_fraction=st.floats(0.01, 0.2),
        shear_guard_fraction=st.floats(0.002, 0.04),
        contact_threshold=st.floats(-100.0, 100.0),
    )


@settings(max_examples=40, deadline=None)
@given(design=_designs(), group=st.integers(0, 1))
def test_delta_is_periodic_continuous_with_continuous_slope(
    design: WaveformDesign, group: int
) -> None:
    alpha = np.linspace(-TWO_PI, 2 * TWO_PI, 30001)
    delta = unit_delta(alpha, design, group)
    slope = unit_delta_slope(alpha, design, group)
    np.testing.assert_allclose(unit_delta(alpha + TWO_PI, design, group), delta, atol=1e-12)
    step = alpha[1] - alpha[0]
    # continuity: a jump would show as a finite difference far above the largest slope
    assert np.max(np.abs(np.diff(delta))) <= np.max(np.abs(slope)) * step * 1.001
    # continuous first derivative: the slope changes at most by its own bounded rate
    h, r = design.linear_half_length, design.retraction_length
    curvature_bound = 12.0 * h / r**2 + 6.0 / r  # max |p''| of the Hermite retraction
    assert np.max(np.abs(np.diff(slope))) <= curvature_bound * step * 1.01
    # the analytic slope is the derivative of δ
    # (central differences err by up to step·curvature where the curvature jumps)
    np.testing.assert_allclose(
        np.gradient(delta, step)[1:-1], slope[1:-1], rtol=0, atol=curvature_bound * step
    )


@settings(max_examples=40, deadline=None)
@given(design=_designs(), group=st.integers(0, 1))
def test_delta_has_unit_slope_wherever_the_group_is_in_contact(
    design: WaveformDesign, group: int
) -> None:
    tables = nominal_tables(design, 4096)
    slope = unit_delta_slope(tables.alpha, design, group)
    assert np.all(slope[tables.contact[group]] == 1.0)
    start, end = design.contact_window(group)
    inside = np.linspace(start, end, 1001)
    np.testing.assert_allclose(
        np.diff(unit_delta(inside, design, group)), inside[1] - inside[0], rtol=1e-9
    )


def test_slope_basis_waveform_terms_are_the_delta_functions() -> None:
    design = WaveformDesign()
    alpha = np.linspace(0.0, TWO_PI, 513)
    terms = SlopeBasis().waveform_terms(alpha, design)
    assert terms.shape == (2, 513, 1)
    np.testing.assert_array_equal(terms[:, :, 0], delta_functions(alpha, design))
    # group 2 is group 1 shifted by half a cycle
    np.testing.assert_allclose(
        unit_delta(alpha + np.pi, design, 1), unit_delta(alpha, design, 0), atol=1e-12
    )
