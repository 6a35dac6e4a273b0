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

from pydantic import BaseModel, ValidationError

MAX_SETTINGS_FILE_BYTES = 1 << 20  # a settings file is a few KiB; refuse a wrong file early


class SettingsFileError(ValueError):
    """A settings file cannot be read, is not TOML, or does not validate."""


def key_path(location: tuple[int | str, ...]) -> str:
    """``("actuators", 0, "bus", "fd")`` → ``actuators[0].bus.fd``."""
    text = ""
    for part in location:
        text += f"[{part}]" if isinstance(part, int) else (f".{part}" if text else str(part))
    return text


# pydantic's error types for a violated numeric bound, and the bound each one names
BOUND_ERRORS = {
    "greater_than": "gt",
    "greater_than_equal": "ge",
    "less_than": "lt",
    "less_than_equal": "le",
}
VALUE_ERROR_PREFIX = "Value error, "  # how pydantic words a validator's own ValueError
MAX_VALUE_CHARS = 40  # a value quoted in an error text (a wrong file can hold megabytes)


def value_text(value: object) -> str:
    """A value as an error text quotes it: numbers as ``%g``, others ``repr``, shortened."""
    try:
        text = f"{value:g}" if isinstance(value, float) else repr(value)
    except ValueError:  # an int beyond Python's digit limit for str()
        return "(a number too long to print)"
    return text if len(text) <= MAX_VALUE_CHARS else text[: MAX_VALUE_CHARS - 1] + "…"


def _number(value: object) -> str:
    return f"{value:g}" if isinstance(value, float | int) else str(value)


def _schema_at(schema: dict[str, Any], location: tuple[int | str, ...]) -> dict[str, Any] | None:
    """The JSON Schema of the value at ``location`` in a model's schema (None: not found)."""
    definitions = schema.get("$defs", {})
    node: dict[str, Any] | None = schema
    for part in location:
        node = _resolve(node, definitions)
        if node is None:
            return None
        fields = node if isinstance(part, int) else node.get("properties", {})
        node = fields.get("items" if isinstance(part, int) else part)
    return _resolve(node, definitions)


def _resolve(node: dict[str, Any] | None, definitions: dict[str, Any]) -> dict[str, Any] | None:
    """Follow ``$ref`` and pick the non-null branch of an ``anyOf`` (an optional field)."""
    while node is not None:
        if "$ref" in node:
            node = definitions.get(str(node["$ref"]).rsplit("/", 1)[-1])
        elif "anyOf" in node:
            branches = [b for b in node["anyOf"] if b.get("type") != "null"]
            node = branches[0] if len(branches) == 1 else None
        else:
            return node
    return None


def allowed_range(schema: dict[str, Any]) -> str | None:
    """``[1, 10000]``, ``(0, 100]``, ``> 0``: a numeric field's bounds (None: it has none)."""
    low = (
        ("[", schema["minimum"]) if "minimum" in schema
        else ("(", schema["exclusiveMinimum"]) if "exclusiveMinimum" in schema else None
    )
    high = (
        ("]", schema["maximum"]) if "maximum" in schema
        else (")", schema["exclusiveMaximum"]) if "exclusiveMaximum" in schema else None
    )
    if low is not None and high is not None:
        return f"{low[0]}{_number(low[1])}, {_number(high[1])}{high[0]}"
    if low is not None:
        return f"{'≥' if low[0] == '[' else '>'} {_number(low[1])}"
    if high is not None:
        return f"{'≤' if high[0] == ']' else '<'} {_number(high[1])}"
    return None


def _bound_sentence(
    where: str, item: Any, schema: dict[str, Any] | None
) -> str:
    """``cycles_per_trial 0 is outside [1, 10000]`` (the whole range when the model is
    known, else the bound that was violated: ``must be > 0``)."""
    value = value_text(item.get("input"))
    field_schema = _schema_at(schema, tuple(item["loc"])) if schema is not None else None
    if field_schema is not None and (span := allowed_range(field_schema)) is not None:
        if span[0] in "[(":
            return f"{where} {value} is outside {span}"
        return f"{where} {value} is not {span}"
    name = BOUND_ERRORS[item["type"]]
    symbol = {"gt": ">", "ge": "≥", "lt": "<", "le": "≤"}[name]
    return f"{where} {value} is not {symbol} {_number(item.get('ctx', {}).get(name))}"


def describe_validation_error(
    error: ValidationError, root: str = "<root>", model: type[BaseModel] | None = None
) -> list[str]:
    """One plain sentence per problem, naming the key, the value and what is allowed.

    Unknown keys: ``key: unknown key``; a violated bound: ``key VALUE is outside [LO, HI]``
    (the whole range read from ``model``'s JSON Schema when given); a validator's own
    message as it is worded; other problems ``key: what pydantic says``. Never a pydantic
    type name, input dump or URL.
    """
    schema = model.model_json_schema() if model is not None else None
    lines = []
    for item in error.errors(include_url=False):
        where = key_path(tuple(item["loc"])) or root
        message = str(item["msg"])
        if item["type"] == "extra_forbidden":
            lines.append(f"{where}: unknown key")
        elif item["type"] in BOUND_ERRORS:
            lines.append(_bound_sentence(where, item, schema))
        elif item["type"] == "finite_number":
            lines.append(f"{where} {value_text(item.get('input'))} is not a finite number")
        elif item["type"] == "value_error" and message.startswith(VALUE_ERROR_PREFIX):
            plain = message.removeprefix(VALUE_ERROR_PREFIX)
            lines.append(plain if not item["loc"] else f"{where}: {plain}")
        elif isinstance(item.get("input"), str | int | float) and item["loc"]:
            lines.append(f"{where} {value_text(item['input'])}: {message}")
        else:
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
