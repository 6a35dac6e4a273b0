"""deploy/piezo-ilc.example.toml names every configuration key once, with its default."""

from __future__ import annotations

import re
import tomllib
from enum import Enum
from pathlib import Path
from typing import Any

import pytest
from pydantic import BaseModel
from pydantic_core import PydanticUndefined

from piezo_ilc.service.config import (
    ActuatorConfig,
    BusSettings,
    CampaignSettings,
    DaemonConfig,
    DivergenceSettings,
    LedgerSettings,
    MotionSettings,
    OperationSettings,
    load_config,
)
from piezo_ilc.service.learning_config import LearningSettings
from piezo_ilc.service.zenoh_api.settings import ZenohSettings

EXAMPLE = Path(__file__).resolve().parents[2] / "deploy" / "piezo-ilc.example.toml"
SECTIONS: dict[str, type[BaseModel]] = {
    "": DaemonConfig,
    "ledger": LedgerSettings,
    "zenoh": ZenohSettings,
    "actuators": ActuatorConfig,
    "actuators.bus": BusSettings,
    "actuators.campaign": CampaignSettings,
    "actuators.divergence": DivergenceSettings,
    "actuators.motion": MotionSettings,
    "actuators.operation": OperationSettings,
    "actuators.learning": LearningSettings,
}
_HEADER = re.compile(r"^\[\[?([\w.]+)\]\]?\s*$")
_KEY = re.compile(r"^(#\s*)?([a-z_][a-z0-9_]*) = (.+)$")


class Entry:
    """One `key = value` line of the example (active or commented out)."""

    def __init__(self, section: str, commented: bool, key: str, rest: str) -> None:
        self.section, self.commented, self.key = section, commented, key
        self.value = tomllib.loads(f"value = {rest}")["value"]  # TOML drops the comment
        self.example = "# example" in rest or "#example" in rest


def entries() -> list[Entry]:
    found: list[Entry] = []
    section = ""
    for line in EXAMPLE.read_text(encoding="utf-8").splitlines():
        header = _HEADER.match(line)
        if header:
            section = header[1]
            continue
        match = _KEY.match(line)
        if match is None:
            continue
        try:
            found.append(Entry(section, match[1] is not None, match[2], match[3]))
        except tomllib.TOMLDecodeError:
            if match[1] is None:
                raise
            # prose in a comment that happens to contain " = "
    return found


def _plain(value: Any) -> Any:
    if isinstance(value, Enum):
        return value.value
    if isinstance(value, Path):
        return str(value)
    if isinstance(value, tuple):
        return list(value)
    return value


def test_every_key_appears_once_in_its_section() -> None:
    seen: dict[tuple[str, str], int] = {}
    for entry in entries():
        seen[(entry.section, entry.key)] = seen.get((entry.section, entry.key), 0) + 1
    expected = {
        (section, key)
        for section, model in SECTIONS.items()
        for key in model.model_fields
        if f"{section}.{key}".lstrip(".") not in SECTIONS  # a table is its own section
    }
    missing = sorted(expected - set(seen))
    unknown = sorted(set(seen) - expected)
    repeated = sorted(k for k, n in seen.items() if n > 1)
    assert (missing, unknown, repeated) == ([], [], [])


def test_each_value_shown_is_the_default_unless_marked_as_an_example() -> None:
    wrong = []
    for entry in entries():
        field = SECTIONS[entry.section].model_fields[entry.key]
        default = field.get_default(call_default_factory=True)
        if entry.example:
            continue
        if default is PydanticUndefined or default is None:
            wrong.append(f"{entry.section}.{entry.key}: no default; mark the line '# example'")
        elif entry.commented:
            wrong.append(f"{entry.section}.{entry.key}: has a default; show it uncommented")
        elif entry.value != _plain(default) or type(entry.value) is not type(_plain(default)):
            wrong.append(f"{entry.section}.{entry.key} = {entry.value!r}, default {default!r}")
    assert wrong == []


@pytest.mark.parametrize("commented", [False, True])
def test_example_values_are_valid(commented: bool, tmp_path: Path) -> None:
    # The file as shipped loads; so does every commented-out example, switched on.
    text = EXAMPLE.read_text(encoding="utf-8")
    if commented:
        switched_off = re.compile(r"^# ([a-z_]+ = .*# example)$", flags=re.MULTILINE)
        assert len(switched_off.findall(text)) == 9
        text = switched_off.sub(r"\1", text)
        path = tmp_path / "all-examples.toml"
        zenoh = tmp_path / "zenoh.json5"
        zenoh.write_text("{}", encoding="utf-8")
        path.write_text(text.replace("/etc/piezo-ilc/zenoh.json5", str(zenoh)), "utf-8")
        config = load_config(path)
        assert config.actuators[0].campaign.cycles_per_trial == 20
        assert config.actuators[0].bus.log_path == Path("/var/log/piezo-ilc/can0.blf")
        assert config.actuators[0].bus.log_max_bytes == 100_000_000
    else:
        config = load_config(EXAMPLE)
        assert config.actuators[0].bus.interface == "socketcan"
