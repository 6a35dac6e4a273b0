"""Daemon configuration: TOML + env overrides, errors that name the key."""

from __future__ import annotations

from pathlib import Path

import pytest

from piezo_ilc.service.config import (
    DEFAULT_METRES_PER_COUNT,
    ConfigError,
    ProfileKind,
    config_from_mapping,
    load_config,
)

REPO = Path(__file__).resolve().parents[2]
MINIMAL = '[[actuators]]\nname = "x"\n'


def _write(tmp_path: Path, text: str) -> Path:
    path = tmp_path / "daemon.toml"
    path.write_text(text, encoding="utf-8")
    return path


def test_example_configuration_loads() -> None:
    config = load_config(REPO / "deploy" / "piezo-ilc.example.toml")
    axis = config.actuators[0]
    assert axis.name == "x"
    assert axis.campaign.step_frequencies_hz == [1.0, 10.0, 21.0, 17.0]
    assert axis.metres_per_count == pytest.approx(DEFAULT_METRES_PER_COUNT, rel=1e-15)
    assert config.zenoh.multicast_scouting is False


def test_defaults(tmp_path: Path) -> None:
    config = load_config(_write(tmp_path, MINIMAL))
    axis = config.actuators[0]
    assert axis.campaign.trials == 20
    assert axis.campaign.profile is ProfileKind.CONSTANT
    assert axis.autostart is False
    assert axis.bus.interface == "virtual"
    assert config.zenoh.listen == ["tcp/127.0.0.1:7447"]


def test_unknown_key_is_named(tmp_path: Path) -> None:
    text = MINIMAL + "[actuators.campaign]\ntrails = 5\n"
    with pytest.raises(ConfigError, match=r"actuators\[0\]\.campaign\.trails: unknown key"):
        load_config(_write(tmp_path, text))


def test_bad_value_is_named(tmp_path: Path) -> None:
    text = MINIMAL + "[actuators.learning]\ngain_ratio = 2.5\n"
    with pytest.raises(ConfigError, match=r"actuators\[0\]\.learning\.gain_ratio"):
        load_config(_write(tmp_path, text))


def test_bad_frequency_is_named(tmp_path: Path) -> None:
    text = MINIMAL + "[actuators.campaign]\nstep_frequencies_hz = [1.0, -3.0]\n"
    with pytest.raises(ConfigError, match=r"step_frequencies_hz.*-3\.0 Hz"):
        load_config(_write(tmp_path, text))


def test_duplicate_names_and_node_ids(tmp_path: Path) -> None:
    with pytest.raises(ConfigError, match=r"unique.*'x'"):
        load_config(_write(tmp_path, MINIMAL + MINIMAL))
    text = MINIMAL + '[[actuators]]\nname = "y"\n'
    with pytest.raises(ConfigError, match="share node_id 1"):
        load_config(_write(tmp_path, text))


def test_no_actuators(tmp_path: Path) -> None:
    with pytest.raises(ConfigError, match="actuators"):
        load_config(_write(tmp_path, "log_level = 'INFO'\n"))


def test_missing_file_and_bad_toml(tmp_path: Path) -> None:
    with pytest.raises(ConfigError, match="cannot read configuration"):
        load_config(tmp_path / "absent.toml")
    with pytest.raises(ConfigError, match="not valid TOML"):
        load_config(_write(tmp_path, "[[actuators]\nname = 'x'\n"))


def test_multicast_interface_refused(tmp_path: Path) -> None:
    text = MINIMAL + "[actuators.bus]\ninterface = 'udp_multicast'\n"
    with pytest.raises(ConfigError, match="udp_multicast is not allowed"):
        load_config(_write(tmp_path, text))


def test_environment_overrides_file(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    text = MINIMAL + "[ledger]\npath = 'from-file.db'\nraw_sample_retention_trials = 7\n"
    monkeypatch.setenv("PIEZO_ILC_LEDGER__PATH", str(tmp_path / "from-env.db"))
    monkeypatch.setenv("PIEZO_ILC_LOG_LEVEL", "DEBUG")
    config = load_config(_write(tmp_path, text))
    assert config.ledger.path == tmp_path / "from-env.db"
    assert config.ledger.raw_sample_retention_trials == 7  # file value kept (deep merge)
    assert config.log_level == "DEBUG"


def test_unknown_environment_override(monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.setenv("PIEZO_ILC_LEDGR__PATH", "x.db")
    with pytest.raises(ConfigError, match="PIEZO_ILC_LEDGR__PATH"):
        config_from_mapping({"actuators": [{"name": "x"}]})


def test_bad_environment_value_named(monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.setenv("PIEZO_ILC_STATUS_PERIOD_S", "-1")
    with pytest.raises(ConfigError, match="status_period_s"):
        config_from_mapping({"actuators": [{"name": "x"}]})


def test_bus_log_path_format(tmp_path: Path) -> None:
    text = MINIMAL + "[actuators.bus]\nlog_path = 'traffic.txt'\n"
    with pytest.raises(ConfigError, match=r"actuators\[0\]\.bus\.log_path.*\.blf or \.asc"):
        load_config(_write(tmp_path, text))
