"""Payload models: committed schemas match, set arguments are bounded, JSON round-trips."""

from __future__ import annotations

import json
import math
import subprocess
import sys

import pytest
from pydantic import ValidationError

from piezo_ilc.service.api.models import (
    ALL_PAYLOADS,
    SCHEMA_VERSION,
    AxisState,
    SchemaVersionMismatch,
    SetParams,
    StatusPayload,
    check_schema_version,
    schema_documents,
)
from piezo_ilc.service.zenoh_api.client import parse_payload
from piezo_ilc.service.zenoh_api.errors import MalformedReply
from tests.operator.rig import REPO
from tests.operator.schema_check import SCHEMA_DIR, errors, load_schema


def test_committed_schemas_equal_the_models() -> None:
    documents = schema_documents()
    assert set(documents) == {f"{m.__name__}.json" for m in ALL_PAYLOADS}
    committed = {p.name: p.read_text() for p in SCHEMA_DIR.glob("*.json")}
    assert committed == documents, "run `piezo-ilc schemas` and commit docs/schemas/"


def test_schemas_check_command_detects_drift(tmp_path: object) -> None:
    from pathlib import Path

    out = Path(str(tmp_path))
    run = [sys.executable, "-m", "piezo_ilc.service.cli.main", "schemas", "--out", str(out)]
    assert subprocess.run(run, cwd=REPO, capture_output=True).returncode == 0
    assert subprocess.run([*run, "--check"], cwd=REPO, capture_output=True).returncode == 0
    (out / "StatusPayload.json").write_text("{}\n")
    stale = subprocess.run([*run, "--check"], cwd=REPO, capture_output=True, text=True)
    assert stale.returncode == 5 and "StatusPayload.json" in stale.stderr


@pytest.mark.parametrize(
    ("fields", "message"),
    [
        ({}, "at least one of"),
        ({"learning_gain": 0.0}, "greater than 0"),
        ({"learning_gain": math.nan}, "finite number"),
        ({"learning_gain": math.inf}, "finite number"),
        ({"cycles_per_trial": 0}, "greater than or equal to 1"),
        ({"step_frequencies_hz": []}, "at least 1 item"),
        ({"step_frequencies_hz": [10.0, 0.0]}, "must be non-zero"),  # < 0: backward
        ({"step_frequencies_hz": [-101.0]}, "greater than or equal to -100"),
        ({"step_frequencies_hz": [math.nan]}, "finite number"),
        ({"gamma": 1.0}, "Extra inputs"),
        ({"learning_gain": True}, "valid number"),  # no bool -> number coercion
        ({"cycles_per_trial": True}, "valid integer"),
        ({"cycles_per_trial": 2.0}, "valid integer"),
        ({"learning_gain": "1e8"}, "valid number"),
        ({"step_frequencies_hz": [False]}, "valid number"),
        ({"schema_version": 1, "learning_gain": 1.0}, "Input should be 3"),
    ],
)
def test_set_params_refuses_out_of_bounds(fields: dict[str, object], message: str) -> None:
    with pytest.raises(ValidationError, match=message):
        SetParams.model_validate(fields)


def test_payloads_validate_against_their_exported_schema() -> None:
    status = StatusPayload(
        actuator="x",
        state=AxisState.RUNNING,
        trial_index=2,
        trial_count=20,
        trial_progress=0.5,
        faults=["encoder"],
        time_unix_s=1.0,
    )
    document = json.loads(status.model_dump_json())
    assert errors(document, load_schema("StatusPayload")) == []
    assert StatusPayload.model_validate_json(status.model_dump_json()) == status
    document["state"] = "dancing"
    document["trial_progress"] = 1.5
    found = errors(document, load_schema("StatusPayload"))
    assert any("dancing" in e for e in found) and any("maximum" in e for e in found)


def test_set_params_from_json_refuses_infinity_and_overflow() -> None:
    for text in (
        '{"learning_gain": Infinity}',
        '{"learning_gain": 1e400}',
        '{"cycles_per_trial": 1e3}',
    ):
        with pytest.raises(ValidationError):
            SetParams.model_validate_json(text)
    assert SetParams.model_validate_json('{"learning_gain": 100}').learning_gain == 100.0


def test_every_payload_carries_the_schema_version_and_documents_its_fields() -> None:
    for model in ALL_PAYLOADS:
        schema = model.model_json_schema()
        assert schema["properties"]["schema_version"]["const"] == SCHEMA_VERSION, model
        undocumented = [
            name for name, field in schema["properties"].items() if "description" not in field
        ]
        assert undocumented == [], (model.__name__, undocumented)
    telemetry = json.loads(schema_documents()["TelemetryPayload.json"])
    assert "board" in telemetry["properties"]["time_s"]["description"]


def test_a_payload_of_another_schema_version_is_refused_by_name() -> None:
    status = StatusPayload(actuator="x", state=AxisState.IDLE, time_unix_s=1.0)
    document = json.loads(status.model_dump_json())
    assert document["schema_version"] == SCHEMA_VERSION
    document["schema_version"] = SCHEMA_VERSION + 1
    document["new_field"] = 1
    with pytest.raises(SchemaVersionMismatch, match="schema_version 4, this piezo-ilc reads"):
        check_schema_version(json.dumps(document), "StatusPayload")
    with pytest.raises(MalformedReply, match=r"piezo/x/status: StatusPayload has schema_version 4"):
        parse_payload(StatusPayload, json.dumps(document).encode(), "piezo/x/status")
    with pytest.raises(MalformedReply, match="not a valid StatusPayload: state"):
        parse_payload(StatusPayload, b'{"actuator": "x", "state": 1, "time_unix_s": 0}', "k")
