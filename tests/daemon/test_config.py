"""Daemon configuration: TOML + env overrides, errors that name the key."""

from __future__ import annotations

from pathlib import Path

import pytest
from pydantic import ValidationError

from piezo_ilc.drivers.protocol.constants import DAC_FULL_SCALE_V, NODE_COUNT
from piezo_ilc.service.cli.main import main
from piezo_ilc.service.config import (
    DEFAULT_METRES_PER_COUNT,
    ConfigError,
    DaemonConfig,
    ProfileKind,
    config_from_mapping,
    load_config,
)
from tests.conftest import free_tcp_port

REPO = Path(__file__).resolve().parents[2]
AXIS = {"name": "x", "bus": {"interface": "virtual", "channel": "piezo0"}}
BUS = '[actuators.bus]\ninterface = "virtual"\nchannel = "piezo0"\n'
MINIMAL = '[[actuators]]\nname = "x"\n' + BUS


def with_bus(lines: str) -> str:
    """One actuator whose [actuators.bus] table also holds ``lines``."""
    return MINIMAL + lines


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


@pytest.mark.parametrize("bad", ["0.0", "-300.0"])
def test_bad_frequency_is_named(tmp_path: Path, bad: str) -> None:
    text = MINIMAL + f"[actuators.campaign]\nstep_frequencies_hz = [1.0, {bad}]\n"
    with pytest.raises(ConfigError, match=rf"step_frequencies_hz.*{bad} Hz"):
        load_config(_write(tmp_path, text))


def test_a_campaign_may_walk_backward_one_direction_per_trial(tmp_path: Path) -> None:
    """Negative frequencies walk backward (issue 19); a trial walks one way, so a stepped
    profile or a ramp through a change of sign is refused by name."""
    text = MINIMAL + "[actuators.campaign]\nstep_frequencies_hz = [1.0, -1.0, 10.0, -10.0]\n"
    campaign = load_config(_write(tmp_path, text)).actuators[0].campaign
    assert campaign.step_frequencies_hz == [1.0, -1.0, 10.0, -10.0]
    for profile, match in (("segments", "must share a sign"), ("ramps", "ramp's ends")):
        with pytest.raises(ConfigError, match=match):
            load_config(_write(tmp_path, text + f'profile = "{profile}"\n'))
    backward = MINIMAL + ('[actuators.campaign]\nstep_frequencies_hz = [-1.0, -10.0]\n'
                          'profile = "ramps"\n')
    assert load_config(_write(tmp_path, backward)).actuators[0].campaign.trials == 20


def test_duplicate_names_and_node_ids(tmp_path: Path) -> None:
    with pytest.raises(ConfigError, match=r"unique.*'x'"):
        load_config(_write(tmp_path, MINIMAL + MINIMAL))
    text = MINIMAL + '[[actuators]]\nname = "y"\n' + BUS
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
    text = '[[actuators]]\nname = "x"\n[actuators.bus]\ninterface = "udp_multicast"\n' \
        'channel = "c"\n'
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
        config_from_mapping({"actuators": [AXIS]})


def test_bad_environment_value_named(monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.setenv("PIEZO_ILC_STATUS_PERIOD_S", "-1")
    with pytest.raises(ConfigError, match="status_period_s"):
        config_from_mapping({"actuators": [AXIS]})


def test_bus_log_path_format(tmp_path: Path) -> None:
    text = with_bus("log_path = 'traffic.txt'\n")
    refused = r"actuators\[0\]\.bus\.log_path: recording path traffic.txt must end in one of"
    with pytest.raises(ConfigError, match=refused):
        load_config(_write(tmp_path, text))


# --- strictness: node range, voltage range, types as written, finite values, bus ------------


def _refused(tmp_path: Path, text: str) -> str:
    with pytest.raises(ConfigError) as caught:
        load_config(_write(tmp_path, text))
    message = str(caught.value)
    assert "Value error" not in message and "errors.pydantic.dev" not in message, message
    return message


@pytest.mark.parametrize("node_id", [0, NODE_COUNT - 1])
def test_node_ids_of_the_protocol_are_accepted(tmp_path: Path, node_id: int) -> None:
    text = f'[[actuators]]\nname = "x"\nnode_id = {node_id}\n' + BUS
    assert load_config(_write(tmp_path, text)).actuators[0].node_id == node_id


@pytest.mark.parametrize("node_id", [NODE_COUNT, 127, -1])
def test_node_id_outside_the_protocol_range_is_refused(tmp_path: Path, node_id: int) -> None:
    text = f'[[actuators]]\nname = "x"\nnode_id = {node_id}\n' + BUS
    message = _refused(tmp_path, text)
    assert f"actuators[0].node_id: node_id {node_id} is outside the protocol's node range " \
        f"0..{NODE_COUNT - 1}" in message


def test_voltage_range_above_the_dac_full_scale_is_refused(tmp_path: Path) -> None:
    message = _refused(tmp_path, MINIMAL + "[actuators.learning]\nvoltage_max = 1000.0\n")
    assert "actuators[0].learning: voltage_max = 1000 V is above the board's DAC full scale " \
        f"(DAC_FULL_SCALE_V = {DAC_FULL_SCALE_V:g} V)" in message


def test_a_voltage_range_below_the_dac_full_scale_is_taken_as_written(tmp_path: Path) -> None:
    # The codes are scaled by the board's full scale, so a 200 V range is a 200 V range
    # (tests/learning/test_waveforms.py checks the codes).
    text = MINIMAL + (
        "[actuators.learning]\nvoltage_max = 200.0\nclamp_clamped = 150.0\n"
        "clamp_lifted = -150.0\n"
    )
    assert load_config(_write(tmp_path, text)).actuators[0].learning.voltage_max == 200.0


def test_voltage_range_at_the_dac_full_scale_is_accepted(tmp_path: Path) -> None:
    text = MINIMAL + f"[actuators.learning]\nvoltage_max = {DAC_FULL_SCALE_V}\n"
    assert load_config(_write(tmp_path, text)).actuators[0].learning.voltage_max == 250.0


def _document(section: str, line: str) -> str:
    """A valid one-axis file with ``line`` placed in ``section`` (top, axis, or a table)."""
    if section == "top":
        return line + "\n" + MINIMAL
    if section == "axis":
        return '[[actuators]]\nname = "x"\n' + line + "\n" + BUS
    if section == "bus":
        return with_bus(line + "\n")
    if section in ("ledger", "zenoh"):
        return MINIMAL + f"[{section}]\n{line}\n"
    return MINIMAL + f"[actuators.{section}]\n{line}\n"


LOOSE_VALUES = [
    # yes/no where a number belongs
    ("top", "status_period_s = true", "status_period_s: expected a number, got a yes/no value"),
    ("top", "telemetry_decimation = true", "telemetry_decimation: expected a whole number"),
    ("top", "learning_processes = false", "learning_processes: expected a whole number"),
    ("ledger", "raw_sample_retention_trials = true",
     "ledger.raw_sample_retention_trials: expected a whole number, got a yes/no value (true)"),
    ("zenoh", "connect_timeout_s = true", "zenoh.connect_timeout_s: expected a number"),
    ("axis", "node_id = true", "actuators[0].node_id: expected a whole number, got a yes/no"),
    ("axis", "metres_per_count = true", "actuators[0].metres_per_count: expected a number"),
    ("bus", "bitrate = true", "actuators[0].bus.bitrate: expected a whole number"),
    ("campaign", "trials = false", "actuators[0].campaign.trials: expected a whole number"),
    ("campaign", "step_frequencies_hz = [1.0, true]",
     "actuators[0].campaign.step_frequencies_hz[1]: expected a number, got a yes/no"),
    ("divergence", "window = true", "actuators[0].divergence.window: expected a whole number"),
    ("learning", "step_size = true", "actuators[0].learning.step_size: expected a number"),
    ("learning", "harmonics = true", "actuators[0].learning.harmonics: expected a whole number"),
    ("learning", "forgetting = [1.0, true]", "actuators[0].learning.forgetting[1]: expected a"),
    ("learning", "forgetting_cutoff_harmonic = true",
     "actuators[0].learning.forgetting_cutoff_harmonic: expected a whole number"),
    # text where a number belongs
    ("campaign", 'trials = "5"', "actuators[0].campaign.trials: expected a whole number, got "
     "the text '5'"),
    ("learning", 'step_size = "3e-7"', "actuators[0].learning.step_size: expected a number, got "
     "the text '3e-7'"),
    ("axis", 'node_id = "1"', "actuators[0].node_id: expected a whole number, got the text"),
    # a fraction where a whole number belongs
    ("campaign", "trials = 5.0", "actuators[0].campaign.trials: expected a whole number, got 5.0"),
    ("learning", "table_length = 1024.0", "actuators[0].learning.table_length: expected a whole"),
    # a number where yes/no belongs
    ("axis", "autostart = 1", "actuators[0].autostart: expected true or false, got 1"),
    ("top", "zenoh_enabled = 0", "zenoh_enabled: expected true or false, got 0"),
    ("bus", "fd = 1", "actuators[0].bus.fd: expected true or false, got 1"),
    ("learning", "slope = 0", "actuators[0].learning.slope: expected true or false, got 0"),
    ("zenoh", 'gossip = "no"', "zenoh.gossip: expected true or false, got the text 'no'"),
    # infinities and NaN
    ("axis", "metres_per_count = inf", "actuators[0].metres_per_count: expected a finite number"),
    ("axis", "min_alpha_coverage_cycles = inf", "min_alpha_coverage_cycles: expected a finite"),
    ("divergence", "absolute_tolerance_m = inf",
     "actuators[0].divergence.absolute_tolerance_m: expected a finite number, got inf"),
    ("campaign", "min_duration_s = nan", "actuators[0].campaign.min_duration_s: expected a finite"),
    ("learning", "learning_gain = inf", "actuators[0].learning.learning_gain: expected a finite"),
    ("learning", "rbf_width = nan", "actuators[0].learning.rbf_width: expected a finite number"),
    ("learning", "forgetting = [1.0, nan]", "actuators[0].learning.forgetting[1]: expected a "
     "finite number, got nan"),
    ("zenoh", "connect_timeout_s = inf", "zenoh.connect_timeout_s: expected a finite number"),
]


@pytest.mark.parametrize(("section", "line", "expected"), LOOSE_VALUES)
def test_values_are_taken_as_written(
    tmp_path: Path, section: str, line: str, expected: str
) -> None:
    assert expected in _refused(tmp_path, _document(section, line))


def test_every_loose_value_is_named_at_once(tmp_path: Path) -> None:
    text = (
        'status_period_s = true\n[[actuators]]\nname = "x"\nnode_id = "3"\n' + BUS
        + "[actuators.learning]\nstep_size = inf\n"
    )
    lines = _refused(tmp_path, text).splitlines()[1:]
    assert [line.split(":")[0].strip() for line in lines] == [
        "status_period_s", "actuators[0].node_id", "actuators[0].learning.step_size"]


def test_integers_are_accepted_where_numbers_belong(tmp_path: Path) -> None:
    text = "status_period_s = 1\n" + MINIMAL + "[actuators.campaign]\nsettle_s = 0\n"
    config = load_config(_write(tmp_path, text))
    assert config.status_period_s == 1.0 and config.actuators[0].campaign.settle_s == 0.0


def test_programmatic_construction_is_as_strict() -> None:
    with pytest.raises(ValidationError, match="expected a whole number, got a yes/no"):
        DaemonConfig(actuators=[{**AXIS, "node_id": True}])


def test_missing_bus_section_is_refused(tmp_path: Path) -> None:
    message = _refused(tmp_path, '[[actuators]]\nname = "x"\n')
    assert "actuators[0].bus: Field required" in message


def test_bus_section_must_name_interface_and_channel(tmp_path: Path) -> None:
    message = _refused(tmp_path, '[[actuators]]\nname = "x"\n[actuators.bus]\nfd = true\n')
    assert "actuators[0].bus.interface: Field required" in message
    assert "actuators[0].bus.channel: Field required" in message


def test_log_format(tmp_path: Path) -> None:
    assert load_config(_write(tmp_path, 'log_format = "json"\n' + MINIMAL)).log_format == "json"
    assert "log_format" in _refused(tmp_path, 'log_format = "xml"\n' + MINIMAL)


def test_environment_numbers_and_switches_are_read_from_text(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    monkeypatch.setenv("PIEZO_ILC_STATUS_PERIOD_S", "0.5")
    monkeypatch.setenv("PIEZO_ILC_ZENOH__CONNECT_TIMEOUT_S", "5")
    monkeypatch.setenv("PIEZO_ILC_ZENOH_ENABLED", "false")
    monkeypatch.setenv("PIEZO_ILC_ZENOH__PREFIX", "1")  # text keys keep their text
    config = load_config(_write(tmp_path, MINIMAL))
    assert config.status_period_s == 0.5 and config.zenoh.connect_timeout_s == 5.0
    assert config.zenoh_enabled is False and config.zenoh.prefix == "1"


@pytest.mark.parametrize(
    ("variable", "value", "expected"),
    [
        ("PIEZO_ILC_STATUS_PERIOD_S", "true", "status_period_s: expected a number, got a yes/no"),
        ("PIEZO_ILC_STATUS_PERIOD_S", "fast", "status_period_s: expected a number, got the text"),
        ("PIEZO_ILC_ZENOH__CONNECT_TIMEOUT_S", "inf", "zenoh.connect_timeout_s: expected a finite"),
        ("PIEZO_ILC_ZENOH_ENABLED", "1", "zenoh_enabled: expected true or false, got 1"),
        ("PIEZO_ILC_ZENOH__LISTEN", "[tcp", "lists and tables are given as JSON"),
    ],
)
def test_bad_environment_values_are_named(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch, variable: str, value: str, expected: str
) -> None:
    monkeypatch.setenv(variable, value)
    assert expected in _refused(tmp_path, MINIMAL)


# --- `piezo-ilc daemon --check`, and Zenoh configuration errors exit 2 ------------------------


def test_check_accepts_a_valid_configuration(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    assert main(["daemon", "--config", str(_write(tmp_path, MINIMAL)), "--check"]) == 0
    out = capsys.readouterr().out
    assert "configuration valid: 1 actuator(s)" in out and "x: node 1 on virtual:piezo0" in out


def test_check_refuses_a_bad_configuration(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    path = _write(tmp_path, '[[actuators]]\nname = "x"\nnode_id = 16\n' + BUS)
    assert main(["daemon", "--config", str(path), "--check"]) == 2
    assert "outside the protocol's node range" in capsys.readouterr().err


@pytest.mark.parametrize("check", [True, False])
@pytest.mark.parametrize(
    ("json5", "expected"),
    [
        (None, "cannot read Zenoh configuration"),  # the file named does not exist
        ("{ mode: 'peer', no_such_key: 1 }", "cannot read Zenoh configuration"),
        ("{ mode: ", "cannot read Zenoh configuration"),
    ],
)
def test_zenoh_configuration_errors_exit_2(
    tmp_path: Path, capsys: pytest.CaptureFixture[str], json5: str | None, expected: str,
    check: bool,
) -> None:
    zenoh_file = tmp_path / "zenoh.json5"
    if json5 is not None:
        zenoh_file.write_text(json5, encoding="utf-8")
    text = (
        f'[ledger]\npath = "{tmp_path / "l.db"}"\n'
        f'[zenoh]\nlisten = ["tcp/127.0.0.1:{free_tcp_port()}"]\nconfig_file = "{zenoh_file}"\n'
        + MINIMAL
    )
    argv = ["daemon", "--config", str(_write(tmp_path, text))] + (["--check"] if check else [])
    assert main(argv) == 2  # systemd: RestartPreventExitStatus=2, no restart loop
    assert expected in capsys.readouterr().err
    assert not (tmp_path / "l.db").exists()  # refused before anything was opened


def test_operation_settings_are_checked(tmp_path: Path) -> None:
    text = MINIMAL + "[actuators.operation]\nmin_position_m = 1e-3\nmax_position_m = -1e-3\n"
    with pytest.raises(ConfigError, match=r"min_position_m .* must be below max_position_m"):
        load_config(_write(tmp_path, text))
    text = MINIMAL + '[actuators.operation]\nlearning_directions = "sideways"\n'
    with pytest.raises(ConfigError, match="learning_directions"):
        load_config(_write(tmp_path, text))
    text = MINIMAL + "[actuators.operation]\nlearning = 1\nposition_gain_per_s = true\n"
    with pytest.raises(ConfigError, match="learning: expected true or false") as raised:
        load_config(_write(tmp_path, text))
    assert "position_gain_per_s: expected a number" in str(raised.value)
    config = load_config(_write(tmp_path, MINIMAL))
    assert config.actuators[0].operation.max_step_frequency_hz == 21.0
    assert config.actuators[0].campaign.settle_s == 0.0  # walking through by default
