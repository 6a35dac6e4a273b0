"""Reading settings files: one TOML loader and one way to word a validation error.

The daemon configuration, the learning settings of the offline CLI and the Zenoh
settings all come from TOML and are validated by pydantic models; these two functions
turn what can go wrong into plain sentences that name the key, never a traceback or a
pydantic URL.
"""

from __future__ import annotations

import tomllib
from pathlib import Path
from typing import Any

from pydantic import ValidationError

MAX_SETTINGS_FILE_BYTES = 1 << 20  # a settings file is a few KiB; refuse a wrong file early


class SettingsFileError(ValueError):
    """A settings file cannot be read, is not TOML, or does not validate."""


def key_path(location: tuple[int | str, ...]) -> str:
    """``("actuators", 0, "bus", "fd")`` → ``actuators[0].bus.fd``."""
    text = ""
    for part in location:
        text += f"[{part}]" if isinstance(part, int) else (f".{part}" if text else str(part))
    return text


def describe_validation_error(error: ValidationError, root: str = "<root>") -> list[str]:
    """One ``key: what is wrong`` line per problem (unknown keys are named as such)."""
    lines = []
    for item in error.errors(include_url=False):
        where = key_path(tuple(item["loc"])) or root
        message = "unknown key" if item["type"] == "extra_forbidden" else item["msg"]
        lines.append(f"{where}: {message}")
    return lines


def read_toml(path: str | Path, what: str = "settings file") -> dict[str, Any]:
    """The parsed TOML document at ``path``; SettingsFileError in plain words otherwise."""
    file = Path(path)
    try:
        size = file.stat().st_size
        if size > MAX_SETTINGS_FILE_BYTES:
            raise SettingsFileError(
                f"{what} {file} is {size} bytes; a settings file is at most "
                f"{MAX_SETTINGS_FILE_BYTES} bytes (is it the right file?)"
            )
        data = file.read_bytes()
    except OSError as exc:
        raise SettingsFileError(f"cannot read {what} {file}: {exc.strerror or exc}") from exc
    try:
        text = data.decode("utf-8")
    except UnicodeDecodeError as exc:
        raise SettingsFileError(
            f"{what} {file} is not a text file (not UTF-8 at byte {exc.start})"
        ) from exc
    try:
        return tomllib.loads(text)
    except tomllib.TOMLDecodeError as exc:
        raise SettingsFileError(f"{what} {file} is not valid TOML: {exc}") from exc
