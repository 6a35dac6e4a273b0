"""Nominal walking waveforms, tables and DAC quantisation."""

from __future__ import annotations

import zlib

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from piezo_ilc.drivers.protocol.constants import DAC_FULL_SCALE_V
from piezo_ilc.service.learning import (
    DAC_FULL_SCALE,
    DesignError,
    WaveformDesign,
    WaveformTables,
    nominal_tables,
)
from tests.learning.helpers import table_following_positions

LENGTHS = [256, 512, 1024, 2048, 4096]


@pytest.mark.parametrize("length", LENGTHS)
def test_nominal_tables_give_mover_position_kappa_alpha(length: int) -> None:
    design = WaveformDesign()
    tables = nominal_tables(design, length)
    alpha = np.linspace(0.3, 0.3 + 6 * np.pi, 5000)
    y = table_following_positions(tables.volts, alpha, design.shear_gain)
    np.testing.assert_allclose(y - y[0], design.step_size * (alpha - alpha[0]), rtol=0, atol=1e-15)


def test_tables_shape_dtype_contact_and_alpha() -> None:
    tables = nominal_tables()
    assert tables.volts.shape == (4, 1024) and tables.volts.dtype == np.float64
    assert tables.contact.shape == (2, 1024) and tables.contact.dtype == np.bool_
    np.testing.assert_allclose(tables.alpha, 2 * np.pi * np.arange(1024) / 1024)
    assert np.array_equal(tables.contact, tables.volts[:2] >= 0.0)
    assert np.all(tables.contact.any(axis=0)), "some entry has no group in contact"
    assert np.any(tables.contact.all(axis=0)), "no takeover"
    with pytest.raises(ValueError):
        tables.volts[0, 0] = 1.0  # read-only


def test_shears_carry_with_slope_kappa_over_c_and_reset_while_lifted() -> None:
    design = WaveformDesign()
    tables = nominal_tables(design, 1024)
    h = 2 * np.pi / 1024
    slope = np.diff(np.concatenate([tables.volts[2:], tables.volts[2:, :1]], axis=1), axis=1) / h
    for k in range(2):
        carrying = tables.contact[k] | np.roll(tables.contact[k], -1)
        np.testing.assert_allclose(
            slope[k][carrying], design.step_size / design.shear_gain, rtol=1e-9
        )
        assert np.min(slope[k][~carrying]) < 0.0, "shear does not retract while lifted"


def test_clamp_swings_are_sampled_over_several_entries() -> None:
    design = WaveformDesign()
    for length in (256, 1024):
        volts = nominal_tables(design, length).volts
        jump = np.abs(np.diff(np.concatenate([volts, volts[:, :1]], axis=1), axis=1))
        swing = design.clamp_clamped - design.clamp_lifted
        # a raised cosine over the transition: the largest step is π/2 · swing / entries
        entries = design.clamp_transition / (2 * np.pi / length)
        assert entries >= 5
        assert jump[:2].max() <= np.pi / 2 * swing / entries * 1.01


@pytest.mark.parametrize("length", LENGTHS)
def test_quantised_within_half_lsb_and_in_range(length: int) -> None:
    tables = nominal_tables(WaveformDesign(), length)
    lsb = DAC_FULL_SCALE_V / DAC_FULL_SCALE  # the board's scaling, whatever voltage_max
    quantised = tables.quantised()
    assert np.max(np.abs(quantised.volts - tables.volts)) <= 0.5 * lsb * (1 + 1e-9)
    codes = tables.to_dac_codes()
    assert codes.dtype == np.int16 and codes.shape == (4, length)
    assert np.max(np.abs(quantised.volts)) <= tables.voltage_max
    assert np.array_equal(WaveformTables.from_dac_codes(codes).to_dac_codes(), codes)


def test_crc32_is_zlib_of_little_endian_codes_in_channel_order() -> None:
    tables = nominal_tables()
    expected = zlib.crc32(tables.to_dac_codes().astype("<i2").tobytes())
    assert tables.crc32() == expected
    other = WaveformTables(tables.volts * 0.5)
    assert other.crc32() != expected


def test_bad_tables_are_refused() -> None:
    good = nominal_tables().volts
    with pytest.raises(DesignError, match="shape"):
        WaveformTables(good[:3])
    with pytest.raises(DesignError, match="power of two"):
        WaveformTables(good[:, :1000])
    bad = good.copy()
    bad[2, 5] = np.nan
    with pytest.raises(DesignError, match="NaN"):
        WaveformTables(bad)
    bad[2, 5] = 250.5
    with pytest.raises(DesignError, match="outside"):
        WaveformTables(bad)
    with pytest.raises(DesignError, match="−32767"):
        WaveformTables.from_dac_codes(np.full((4, 256), -32768, dtype=np.int16))
    with pytest.raises(DesignError, match="integers"):
        WaveformTables.from_dac_codes(np.zeros((4, 256)))


def test_bad_designs_are_refused() -> None:
    with pytest.raises(DesignError, match="straddle"):
        WaveformDesign(contact_threshold=250.0)
    with pytest.raises(DesignError, match="exceeds the voltage range"):
        WaveformDesign(step_size=6e-7)
    with pytest.raises(DesignError, match="finite"):
        WaveformDesign(shear_gain=float("nan"))
    with pytest.raises(DesignError, match="do not fit"):
        WaveformDesign(clamp_transition_fraction=0.5)
    with pytest.raises(DesignError, match="table length"):
        nominal_tables(WaveformDesign(), 1000)
    with pytest.raises(DesignError, match="shorter than one table entry"):
        nominal_tables(WaveformDesign(shear_guard_fraction=0.002), 256)


@settings(max_examples=25, deadline=None)
@given(
    threshold=st.floats(-150.0, 150.0),
    takeover=st.floats(0.02, 0.1),
    guard=st.floats(0.005, 0.03),
    ratio=st.floats(0.5, 1.0),
)
def test_any_valid_design_walks_at_kappa(
    threshold: float, takeover: float, guard: float, ratio: float
) -> None:
    design = WaveformDesign(
        step_size=3e-7 * ratio,
        contact_threshold=threshold,
        takeover_fraction=takeover,
        shear_guard_fraction=guard,
    )
    tables = nominal_tables(design, 1024)
    assert np.max(np.abs(tables.volts)) <= design.voltage_max
    alpha = np.linspace(1.0, 1.0 + 4 * np.pi, 3000)
    y = table_following_positions(tables.volts, alpha, design.shear_gain, None, threshold)
    np.testing.assert_allclose(y - y[0], design.step_size * (alpha - alpha[0]), rtol=0, atol=1e-15)


def test_codes_use_the_boards_full_scale_not_the_tables_range() -> None:
    # A 200 V clamp learned with voltage_max = 220 V must reach the board as 200 V (it
    # went out as 220/250 of it when the codes were scaled by voltage_max).
    volts = np.full((4, 256), 200.0)
    volts[2:] = -150.0
    codes = WaveformTables(volts, voltage_max=220.0).to_dac_codes()
    board_volts = codes / DAC_FULL_SCALE * DAC_FULL_SCALE_V
    np.testing.assert_allclose(board_volts, volts, rtol=0, atol=0.5 * DAC_FULL_SCALE_V / 32767)
    back = WaveformTables.from_dac_codes(codes, voltage_max=220.0)
    np.testing.assert_allclose(back.volts, volts, rtol=0, atol=DAC_FULL_SCALE_V / 32767)
