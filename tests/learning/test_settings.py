"""LearningSettings: TOML names, validation messages, unknown keys."""

from __future__ import annotations

from pathlib import Path

import pytest
from pydantic import ValidationError

from piezo_ilc.service.config_files import SettingsFileError
from piezo_ilc.service.learning_config import LearningSettings, load_learning_settings
from tests.learning.helpers import assert_settings_refused


def test_defaults_build_the_default_config() -> None:
    config = LearningSettings().to_learning_config()
    assert config.harmonics == 100 and config.table_length == 1024
    assert config.gain_ratio == pytest.approx(1.0)
    assert LearningSettings().to_config() == config


def test_gain_outside_the_bound_is_a_validation_error() -> None:
    with pytest.raises(ValidationError, match="0 < γ·ĉ < 2"):
        LearningSettings(learning_gain=7e8)
    with pytest.raises(ValueError, match="0 < γ·ĉ < 2"):  # ValidationError is a ValueError
        LearningSettings.model_validate({"shear_gain": 3e-9, "learning_gain": 1e9})


def test_gain_ratio_is_relative_to_the_shear_gain() -> None:
    settings = LearningSettings(shear_gain=6e-9, gain_ratio=1.0)
    assert settings.to_learning_config().learning_gain == pytest.approx(1.0 / 6e-9)


def test_toml_file_with_overrides(tmp_path: Path) -> None:
    path = tmp_path / "learning.toml"
    path.write_text("[learning]\nharmonics = 20\ntable_length = 512\nrbf_count = 0\n")
    settings = load_learning_settings(path, {"harmonics": 30, "forgetting": None})
    assert settings.harmonics == 30 and settings.table_length == 512
    assert settings.forgetting == 1.0


def test_unknown_and_bad_keys_are_named(tmp_path: Path) -> None:
    path = tmp_path / "bad.toml"
    assert_settings_refused(path, "[learning]\nharmonix = 20\n", "harmonix: unknown key")
    assert_settings_refused(
        path, "[learnin]\nharmonics = 20\n", "unknown top-level keys \\['learnin'\\]"
    )
    assert_settings_refused(path, "[learning]\ntable_length = 1000\n", "power of two")
    assert_settings_refused(path, "[learning\n", "not valid TOML")
    with pytest.raises(SettingsFileError, match="cannot read"):
        load_learning_settings(tmp_path / "missing.toml")
