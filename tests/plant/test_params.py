"""Actuator descriptions: shipped TOMLs load, bad descriptions fail naming the problem."""

from __future__ import annotations

import math
from pathlib import Path

import pytest

from piezo_ilc.sim_bus.plant import (
    ActuatorConfigError,
    ActuatorParams,
    builtin_actuators,
    load_actuator,
)
from piezo_ilc.sim_bus.plant.params import SECTIONS

DEFAULT_TOML = Path(__file__).parents[2] / "sim_bus" / "plant" / "actuators" / "default.toml"


def test_shipped_actuators_load_and_differ() -> None:
    assert set(builtin_actuators()) >= {"default", "stiff-hysteretic"}
    default = load_actuator("default")
    other = load_actuator("stiff-hysteretic")
    assert default.name == "default" and other.name == "stiff-hysteretic"
    assert other.hysteresis_fraction > default.hysteresis_fraction
    assert other.shear_gains_m_per_v != default.shear_gains_m_per_v


def test_default_matches_the_shared_contract() -> None:
    params = load_actuator("default")
    assert (params.voltage_min, params.voltage_max) == (-250.0, 250.0)
    assert params.sample_rate_hz == 10_000.0
    assert params.encoder_period_m == 0.5e-6
    assert params.encoder_counts_per_period == 4096
    assert math.isclose(params.metres_per_count, 0.5e-6 / 4096, rel_tol=1e-15)
    assert params.step_size_m_per_rad == 3e-7
    assert params.nominal_shear_gain_m_per_v == 3e-9
    assert params.contact_threshold_v == 0.0


def test_toml_sets_every_field_the_dataclass_has() -> None:
    # Each field lives in exactly one section, and the shipped default file spells out
    # every one of them (so the document in docs/simulator.md stays complete).
    fields = set(ActuatorParams.__dataclass_fields__)
    listed = [key for keys in SECTIONS.values() for key in keys]
    assert sorted(listed) == sorted(fields)
    text = DEFAULT_TOML.read_text(encoding="utf-8")
    for name in fields:
        assert f"\n{name} = " in text, name


def test_load_from_path(tmp_path: Path) -> None:
    path = tmp_path / "mine.toml"
    path.write_text('[actuator]\nname = "mine"\n[shear]\nshear_gain_group1_m_per_v = 3.3e-9\n')
    params = load_actuator(path)
    assert params.name == "mine"
    assert params.shear_gain_group1_m_per_v == 3.3e-9
    assert params.voltage_max == 250.0  # unspecified keys keep their defaults


@pytest.mark.parametrize(
    ("text", "needle"),
    [
        ("[shear]\nshear_gain_group3_m_per_v = 1e-9\n", "shear_gain_group3_m_per_v"),
        ("[gearbox]\nratio = 3\n", "gearbox"),
        ("[encoder]\nvoltage_max = 100.0\n", "voltage_max"),  # right key, wrong section
        ("[shear]\nshear_gain_group1_m_per_v = nan\n", "finite"),
        ("[shear]\nshear_gain_group1_m_per_v = -1e-9\n", "shear_gain_group1_m_per_v"),
        ('[shear]\nshear_gain_group1_m_per_v = "big"\n', "shear_gain_group1_m_per_v"),
        ("[encoder]\nencoder_counts_per_period = 4096.5\n", "encoder_counts_per_period"),
        ("[creep]\ncreep = 1\n", "creep"),
        ('[hysteresis]\nhysteresis_model = "preisach"\n', "hysteresis_model"),
        ("[drive]\ncontact_threshold_v = 300.0\n", "contact_threshold_v"),
        ("[drive\nbroken", "invalid TOML"),
        ("drive = 3\n", "must be a table"),
    ],
)
def test_bad_descriptions_raise_naming_the_problem(tmp_path: Path, text: str, needle: str) -> None:
    path = tmp_path / "bad.toml"
    path.write_text(text)
    with pytest.raises(ActuatorConfigError, match=needle):
        load_actuator(path)


def test_unknown_name_is_a_config_error() -> None:
    with pytest.raises(ActuatorConfigError, match="no actuator named"):
        load_actuator("no-such-actuator")
    assert issubclass(ActuatorConfigError, ValueError)


def test_replace_validates_and_rejects_unknown_names() -> None:
    params = load_actuator("default")
    with pytest.raises(ActuatorConfigError, match="unknown"):
        params.replace(gear_ratio=2.0)
    with pytest.raises(ActuatorConfigError, match="contact_substeps"):
        params.replace(contact_substeps=0)
    assert params.replace(creep=False).creep is False
    assert params.creep is True  # frozen original untouched


def test_switches_turn_the_right_sources_off() -> None:
    params = load_actuator("stiff-hysteretic")
    clean = params.without_alpha_reproducible()
    assert clean.shear_gains_m_per_v == (3e-9, 3e-9)
    assert clean.hysteresis_model == "none"
    assert clean.clamp_tilt_group1_rad == clean.engagement_offset_group2_m == 0.0
    assert clean.creep and clean.amplifier_lag and clean.encoder_noise_m > 0.0
    ideal = params.ideal()
    assert not ideal.creep and not ideal.amplifier_lag
    assert ideal.encoder_noise_m == ideal.vibration_amplitude_m == 0.0
