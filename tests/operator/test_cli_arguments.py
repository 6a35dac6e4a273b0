"""The CLI's command line: negative numbers as option values, and the wording of errors.

In-process (the parser and the wording functions): fast, and what the subprocess rows of
test_exit_codes.py and test_lab_cmd.py then show end to end.
"""

from __future__ import annotations

import pytest
from pydantic import ValidationError

from piezo_ilc.service.api.models import JogParams, MoveParams, SetParams
from piezo_ilc.service.cli.main import build_parser
from piezo_ilc.service.cli.operator_cmd import refusal_sentence
from piezo_ilc.service.config_files import describe_validation_error


@pytest.mark.parametrize(
    ("argv", "field", "value"),
    [
        (["move", "x", "--to", "-40e-6"], "position_m", -40e-6),
        (["move", "x", "--to=-40e-6"], "position_m", -40e-6),
        (["move", "x", "--to", "-40"], "position_m", -40.0),
        (["move", "x", "--to", "-.5"], "position_m", -0.5),
        (["move", "x", "--to", "-1.5E+3"], "position_m", -1500.0),
        (["move", "x", "--to", "-2e-5", "--max-frequency", "-5"], "max_step_frequency_hz", -5.0),
        (["jog", "x", "--velocity", "-20e-6"], "velocity_m_per_s", -20e-6),
        (["set", "x", "--gain", "-1e-3"], "gain", -1e-3),
    ],
)
def test_negative_numbers_are_values(argv: list[str], field: str, value: float) -> None:
    assert getattr(build_parser().parse_args(argv), field) == pytest.approx(value)


@pytest.mark.parametrize("argv", [["move", "x", "--to", "-x"], ["move", "x", "--to", "-e5"]])
def test_what_is_no_number_is_still_an_option(
    argv: list[str], capsys: pytest.CaptureFixture[str]
) -> None:
    with pytest.raises(SystemExit) as caught:
        build_parser().parse_args(argv)
    assert caught.value.code == 2
    assert "expected one argument" in capsys.readouterr().err


def _problems(model: type[SetParams | MoveParams | JogParams], data: str) -> list[str]:
    with pytest.raises(ValidationError) as caught:
        model.model_validate_json(data)
    return describe_validation_error(caught.value, "arguments", model)


@pytest.mark.parametrize(
    ("model", "data", "sentence"),
    [
        (SetParams, '{"cycles_per_trial": 0}', "cycles_per_trial 0 is outside [1, 10000]"),
        (SetParams, '{"cycles_per_trial": 20000}', "cycles_per_trial 20000 is outside [1, 10000]"),
        (SetParams, '{"learning_gain": -1}', "learning_gain -1 is not > 0"),
        (SetParams, '{"step_frequencies_hz": [1, 500]}',
         "step_frequencies_hz[1] 500 is outside [-100, 100]"),
        (SetParams, '{"gain": 1}', "gain: unknown key"),
        (SetParams, '{"learning_gain": "a"}', "learning_gain 'a': Input should be a valid number"),
        (MoveParams, '{"position_m": NaN}', "position_m nan is not a finite number"),
        (MoveParams, '{"position_m": 0, "max_step_frequency_hz": 0}',
         "max_step_frequency_hz 0 is outside [1, 100]"),
        (JogParams, '{"velocity_m_per_s": Infinity}',
         "velocity_m_per_s inf is not a finite number"),
    ],
)
def test_validation_errors_name_field_value_and_range(
    model: type[SetParams | MoveParams | JogParams], data: str, sentence: str
) -> None:
    assert _problems(model, data) == [sentence]


def test_without_the_model_the_violated_bound_is_named() -> None:
    with pytest.raises(ValidationError) as caught:
        SetParams.model_validate({"cycles_per_trial": 0})
    assert describe_validation_error(caught.value) == ["cycles_per_trial 0 is not ≥ 1"]


def test_a_validators_own_sentence_is_kept_without_pydantic_words() -> None:
    from piezo_ilc.service.learning_config import LearningSettings

    with pytest.raises(ValidationError) as caught:
        LearningSettings.model_validate({"step_size": 3e-7, "learning_gain": 1e20})
    (line,) = describe_validation_error(caught.value, "settings")
    assert "0 < γ·ĉ < 2" in line and "1e+20" in line
    assert not any(w in line for w in ("Value error", "type=", "pydantic", "input_value")), line


@pytest.mark.parametrize(
    ("reason", "sentence"),
    [
        ("move refused: target 1 m is beyond", "move refused: target 1 m is beyond"),
        ("the board is latched", "move refused: the board is latched"),
        ("", "move refused (no reason given)"),
        ("moveable thing", "move refused: moveable thing"),
    ],
)
def test_a_refusal_names_its_command_once(reason: str, sentence: str) -> None:
    assert refusal_sentence("move", reason) == sentence
