"""The per-harmonic robustness (Q) filter: validation, the identity case, the filtered
fixed point on a pure-gain plant, the roll-off profile, and the filter in the state."""

from __future__ import annotations

import argparse
import json
from pathlib import Path

import numpy as np
import numpy.typing as npt
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from piezo_ilc.service.cli.tables_cmd import add_learning_arguments, settings_from_args
from piezo_ilc.service.learning import (
    ConfigurationError,
    Learner,
    LearningConfig,
    LearningState,
    StateMismatch,
    parameter_names,
    rolloff_forgetting,
)
from piezo_ilc.service.learning_config import LearningSettings, load_learning_settings
from tests.learning.helpers import assert_settings_refused, pure_gain_positions, step_profile_alpha

FloatArray = npt.NDArray[np.float64]
C_HAT = 3e-9
M = 80  # harmonics of the fixed-point test (needs table_length >= 4·M = 320)
D3 = (6e-9, -4e-9)  # (cos, sin) amplitudes of the disturbance at harmonic 3 [m]
D80 = (3e-9, 5e-9)  # ... and at harmonic 80 [m]


def _alpha() -> FloatArray:
    # time-equidistant at 10 kHz with f_α stepping: non-equidistant, varied angles
    return step_profile_alpha((1.0, 10.0, 21.0, 17.0), 0.25, alpha0=0.4)[1]


def _disturbance(alpha: FloatArray) -> FloatArray:
    return (
        D3[0] * np.cos(3 * alpha)
        + D3[1] * np.sin(3 * alpha)
        + D80[0] * np.cos(80 * alpha)
        + D80[1] * np.sin(80 * alpha)
    )


def _run(learner: Learner, trials: int, shear_gain: float) -> list[LearningState]:
    """States after 0 … ``trials`` updates on the pure-gain plant y = κα + d + c·u."""
    alpha = _alpha()
    states = [learner.initial_state()]
    for _ in range(trials):
        y = pure_gain_positions(learner, states[-1], alpha, shear_gain, _disturbance)
        states.append(learner.learn(states[-1], alpha, y).state)
    return states


# -- validation -----------------------------------------------------------------------


@pytest.mark.parametrize(
    ("kwargs", "message"),
    [
        ({"harmonics": 4, "forgetting": [1.0, 1.0, 1.0]}, "3 factors but there are 4 harmonics"),
        ({"harmonics": 2, "forgetting": []}, "0 factors but there are 2 harmonics"),
        ({"harmonics": 3, "forgetting": [1.0, 0.0, 1.0]}, r"forgetting\[1\] \(harmonic 2\)"),
        ({"harmonics": 3, "forgetting": [1.0, 1.0, 1.5]}, r"harmonic 3\) must be in \(0, 1\]"),
        ({"harmonics": 2, "forgetting": [float("nan"), 1.0]}, r"harmonic 1\) is NaN"),
        ({"harmonics": 2, "forgetting": [1.0, "x"]}, "must be a number"),
        ({"forgetting": float("nan")}, "forgetting is NaN"),
        ({"forgetting": 0.0}, r"forgetting must be in \(0, 1\], got 0.0"),
        ({"forgetting": -0.5}, r"must be in \(0, 1\]"),
        ({"forgetting": float("inf")}, r"must be in \(0, 1\]"),
        ({"forgetting": "0.9"}, "a number in .* or a sequence"),
        ({"forgetting": np.ones((2, 50))}, "must be 1-D"),
        ({"forgetting_cutoff_harmonic": 0}, "must be >= 1"),
        ({"forgetting_cutoff_harmonic": 2.5}, "must be an integer"),
        ({"harmonics": 0, "forgetting_cutoff_harmonic": 5}, "no Fourier harmonics"),
        (
            {"harmonics": 2, "forgetting": [1.0, 0.5], "forgetting_cutoff_harmonic": 1},
            "needs a single forgetting factor",
        ),
    ],
)
def test_invalid_forgetting_is_refused_with_a_clear_message(
    kwargs: dict[str, object], message: str
) -> None:
    with pytest.raises(ConfigurationError, match=message):
        LearningConfig(**kwargs)  # type: ignore[arg-type]


def test_a_sequence_is_stored_as_a_tuple_of_floats() -> None:
    array = np.array([1.0, 0.5, 0.25])  # accepted at run time, as any 1-D sequence
    config = LearningConfig(harmonics=3, forgetting=array)  # type: ignore[arg-type]
    assert config.forgetting == (1.0, 0.5, 0.25)
    assert config == LearningConfig(harmonics=3, forgetting=[1, 0.5, 0.25])
    hash(config)  # still usable as a key


def test_q_per_parameter_follows_the_theta_order() -> None:
    # no fit here, so RBF next to Fourier (ill-conditioned in a fit) is fine
    per_harmonic = LearningConfig(harmonics=3, rbf_count=2, forgetting=[1.0, 0.5, 0.25])
    names = parameter_names(per_harmonic.basis_families())
    q = dict(zip(names, per_harmonic.forgetting_factors(), strict=True))
    assert [q[f"cos{i}"] for i in (1, 2, 3)] == [1.0, 0.5, 0.25]
    assert [q[f"sin{i}"] for i in (1, 2, 3)] == [1.0, 0.5, 0.25]
    assert q["rbf0"] == q["rbf1"] == q["slope"] == 1.0  # a list filters harmonics only
    assert q["constant"] == 1.0  # not accumulated: the entry only keeps the alignment

    scalar = LearningConfig(harmonics=4, rbf_count=2, forgetting=0.8, forgetting_cutoff_harmonic=2)
    names = parameter_names(scalar.basis_families())
    q = dict(zip(names, scalar.forgetting_factors(), strict=True))
    np.testing.assert_allclose([q[f"sin{i}"] for i in (1, 2, 3, 4)], [0.8, 0.8, 0.8 * 4 / 9, 0.2])
    assert q["rbf0"] == q["slope"] == 0.8  # the scalar, roll-off or not
    assert q["constant"] == 1.0


# -- the identity filter --------------------------------------------------------------


def test_q_one_everywhere_is_exactly_no_filter() -> None:
    harmonics = 12
    unfiltered = Learner(LearningConfig(harmonics=harmonics))
    alpha = _alpha()
    variants = [
        LearningConfig(harmonics=harmonics, forgetting=[1.0] * harmonics),
        LearningConfig(harmonics=harmonics, forgetting=1.0, forgetting_cutoff_harmonic=harmonics),
    ]
    for config in variants:
        learner = Learner(config)
        assert np.all(learner.forgetting == 1.0)
        reference = unfiltered.initial_state()
        state = learner.initial_state()
        for _ in range(3):
            y = pure_gain_positions(unfiltered, reference, alpha, 1.2 * C_HAT, _disturbance)
            expected = unfiltered.learn(reference, alpha, y)
            outcome = learner.learn(state, alpha, y)
            # bit for bit: θ_u + γ·θ_e on the applied terms, γ·θ_e on the constant
            step = config.learning_gain * outcome.theta_error
            np.testing.assert_array_equal(outcome.state.theta_u[:-1], (state.theta_u + step)[:-1])
            np.testing.assert_array_equal(outcome.state.theta_u[-1], step[-1])
            np.testing.assert_array_equal(outcome.state.theta_u, expected.state.theta_u)
            assert outcome.state == expected.state  # same recorded filter too
            reference, state = expected.state, outcome.state


# -- the filtered fixed point ---------------------------------------------------------


def _filtered_trajectory(
    d: float, q: float, gamma: float, c: float, trials: int
) -> tuple[float, float]:
    r"""Closed form of the filtered update for one coefficient on the pure-gain plant.

    The error coefficient is θ_e = −d − c·θ_j, so θ_{j+1} = q·(θ_j + γ·θ_e) =
    r·θ_j − qγd with r = q(1 − γc). From θ_0 = 0:

    .. math:: \theta_J = \theta_\infty (1 - r^J), \qquad
              \theta_\infty = \frac{-q\gamma d}{1 - q(1 - \gamma c)}
              = -\frac{d}{c}\,\frac{q\gamma c}{1 - q + q\gamma c},

    i.e. the unfiltered limit −d/c damped by ρ = qγc / (1 − q + qγc) (ρ = 1 for q = 1).
    Returns (θ_J, θ_∞).
    """
    r = q * (1.0 - gamma * c)
    theta_inf = -q * gamma * d / (1.0 - r)
    return theta_inf * (1.0 - r**trials), theta_inf


@pytest.mark.parametrize(
    ("filter_kwargs", "gain_ratio", "plant_ratio"),
    [
        # explicit list: full learning to harmonic 40, q = 0.6 above
        ({"forgetting": [1.0] * 40 + [0.6] * 40}, 0.5, 1.3),
        # roll-off: q_80 = (40/80)² = 0.25; γc = 1.6 still converges (|r| < 1 for any q)
        ({"forgetting_cutoff_harmonic": 40}, 1.6, 1.0),
    ],
)
def test_filtered_harmonic_settles_at_the_damped_fixed_point(
    filter_kwargs: dict[str, object], gain_ratio: float, plant_ratio: float
) -> None:
    config = LearningConfig(
        harmonics=M,
        learning_gain=gain_ratio / C_HAT,
        **filter_kwargs,  # type: ignore[arg-type]
    )
    c = plant_ratio * C_HAT
    gamma = config.learning_gain
    trials = 60  # |1 − γc|^60 <= 0.6^60 ≈ 5e-14: harmonic 3 has converged to rounding
    learner = Learner(config)
    theta = _run(learner, trials, c)[-1].theta_u
    index = {name: k for k, name in enumerate(learner.parameter_names)}
    q3, q80 = config.harmonic_forgetting[[2, 79]]
    assert q3 == 1.0 and q80 < 1.0
    for name, d, q in (
        ("cos3", D3[0], q3),
        ("sin3", D3[1], q3),
        ("cos80", D80[0], q80),
        ("sin80", D80[1], q80),
    ):
        expected, limit = _filtered_trajectory(d, q, gamma, c, trials)
        # the fit is exact up to rounding (no noise), so only float error separates them
        np.testing.assert_allclose(theta[index[name]], expected, rtol=1e-9, err_msg=name)
        if q == 1.0:
            # harmonic 3 converges fully: u cancels d (θ = −d/c)
            np.testing.assert_allclose(theta[index[name]], -d / c, rtol=1e-9, err_msg=name)
        else:
            # harmonic 80 is damped to ρ·(−d/c), ρ < 1 (and the trajectory is there)
            rho = q * gamma * c / (1.0 - q + q * gamma * c)
            np.testing.assert_allclose(limit, rho * (-d / c), rtol=1e-12)
            np.testing.assert_allclose(theta[index[name]], limit, rtol=1e-9, err_msg=name)
            assert rho < 0.999
    others = [k for name, k in index.items() if name not in ("cos3", "sin3", "cos80", "sin80")]
    # no disturbance elsewhere: those parameters stay at rounding level (|θ| ≈ 1 V above)
    np.testing.assert_allclose(theta[others[:-1]], 0.0, atol=1e-9)  # constant: an offset


# -- the roll-off profile -------------------------------------------------------------


@settings(max_examples=50, deadline=None)
@given(
    q=st.floats(1e-3, 1.0),
    cutoff=st.integers(1, 120),
    harmonics=st.integers(0, 150),
)
def test_rolloff_is_q_up_to_the_cutoff_and_non_increasing_above(
    q: float, cutoff: int, harmonics: int
) -> None:
    profile = rolloff_forgetting(q, cutoff, harmonics)
    assert profile.shape == (harmonics,)
    assert np.all(profile[:cutoff] == q)  # exactly q, not approximately
    assert np.all(np.diff(profile) <= 0.0)
    assert np.all(profile > 0.0)
    i = np.arange(cutoff + 1, harmonics + 1)
    np.testing.assert_allclose(profile[cutoff:], q * (cutoff / i) ** 2, rtol=1e-15)
    config = LearningConfig(
        harmonics=max(1, min(harmonics, 100)), forgetting=q, forgetting_cutoff_harmonic=cutoff
    )
    np.testing.assert_array_equal(
        config.harmonic_forgetting, rolloff_forgetting(q, cutoff, config.harmonics)
    )


# -- settings, command line -----------------------------------------------------------


def test_settings_take_a_float_a_list_or_a_cutoff(tmp_path: Path) -> None:
    path = tmp_path / "learning.toml"
    path.write_text("[learning]\nforgetting = 0.99\n")
    assert load_learning_settings(path).to_config().forgetting == 0.99
    path.write_text("[learning]\nharmonics = 3\nforgetting = [1.0, 0.5, 0.25]\n")
    settings_ = load_learning_settings(path)
    assert settings_.to_config().forgetting == (1.0, 0.5, 0.25)
    # the daemon ships settings as JSON to its workers: the list survives the round trip
    assert LearningSettings.model_validate_json(settings_.model_dump_json()) == settings_
    path.write_text("[learning]\nforgetting = 0.9\nforgetting_cutoff_harmonic = 50\n")
    config = load_learning_settings(path).to_config()
    assert config.forgetting_cutoff_harmonic == 50
    assert config.harmonic_forgetting[49] == 0.9 and config.harmonic_forgetting[99] < 0.9
    assert_settings_refused(
        path,
        "[learning]\nharmonics = 3\nforgetting = [1.0, 0.5]\n",
        "2 factors but there are 3 harmonics",
    )
    assert_settings_refused(
        path, "[learning]\nforgetting_cutof = 50\n", "forgetting_cutof: unknown key"
    )
    assert_settings_refused(
        path, "[learning]\nforgetting_cutoff_harmonic = 0\n", "forgetting_cutoff_harmonic"
    )


def test_command_line_overrides(tmp_path: Path) -> None:
    parser = argparse.ArgumentParser()
    add_learning_arguments(parser)
    path = tmp_path / "learning.toml"
    path.write_text("[learning]\nharmonics = 3\nforgetting = [1.0, 0.5, 0.25]\n")
    # --forgetting (a float) replaces the file's list
    args = parser.parse_args(["--config", str(path), "--forgetting", "0.95"])
    assert settings_from_args(args).to_config().forgetting == 0.95
    args = parser.parse_args(["--forgetting", "0.9", "--forgetting-cutoff", "40"])
    config = settings_from_args(args).to_config()
    assert config.forgetting == 0.9 and config.forgetting_cutoff_harmonic == 40


# -- the filter in the state ----------------------------------------------------------


def test_state_records_the_filter_and_refuses_another() -> None:
    config = LearningConfig(harmonics=5, forgetting_cutoff_harmonic=2)
    learner = Learner(config)
    state = _run(learner, 1, C_HAT)[-1]
    assert state.forgetting == tuple(config.forgetting_factors())
    data = json.loads(state.to_json())
    assert data["version"] == 2 and data["forgetting"] == list(state.forgetting or ())
    assert LearningState.from_json(state.to_json(), config) == state
    # the same effective filter written as a list is the same filter (with q = 1 the
    # slope factor is 1 in both forms)
    same = LearningConfig(harmonics=5, forgetting=config.harmonic_forgetting.tolist())
    assert LearningState.from_json(state.to_json(), same) == state
    for foreign in (LearningConfig(harmonics=5), LearningConfig(harmonics=5, forgetting=0.99)):
        with pytest.raises(StateMismatch, match="forgetting filter does not match"):
            LearningState.from_json(state.to_json(), foreign)
        with pytest.raises(StateMismatch, match="forgetting filter does not match"):
            Learner(foreign).learn(state, _alpha(), 3e-7 * _alpha())
    # the message names the first parameter whose factor differs
    profile = config.harmonic_forgetting.tolist()
    profile[2] = 0.5
    with pytest.raises(StateMismatch, match=r"first at cos3: q = 0\.444.* 0\.5 configured"):
        LearningState.from_json(state.to_json(), LearningConfig(harmonics=5, forgetting=profile))


def test_malformed_filter_in_the_json_is_refused() -> None:
    state = Learner(LearningConfig(harmonics=3)).initial_state()
    data = json.loads(state.to_json())
    for value, message in (
        ([1.0] * 3, "3 factors but theta_u has 8"),
        ([1.0] * 7 + [0.0], r"in \(0, 1\]"),
        ("all", "list of numbers"),
        ([True] * 8, "list of numbers"),
    ):
        data["forgetting"] = value
        with pytest.raises(StateMismatch, match=message):
            LearningState.from_json(json.dumps(data))
    del data["forgetting"]
    with pytest.raises(StateMismatch, match="needs 'forgetting'"):
        LearningState.from_json(json.dumps(data))
    data["version"] = 3
    with pytest.raises(StateMismatch, match="version 1 or 2"):
        LearningState.from_json(json.dumps(data))


def test_version_one_state_has_no_recorded_filter_and_is_continued() -> None:
    # written before the filter was recorded: continued under whatever is configured
    config = LearningConfig(harmonics=3, forgetting=0.9)
    learner = Learner(config)
    legacy = json.dumps(
        {
            "format": "piezo-ilc/learning-state",
            "version": 1,
            "iteration": 4,
            "basis": ["fourier(3)", "slope", "constant"],
            "theta_u": [0.5] * 8,
        }
    )
    state = LearningState.from_json(legacy, config)
    assert state.forgetting is None
    assert json.loads(state.to_json()) == json.loads(legacy)  # re-written as it was
    with pytest.raises(StateMismatch, match="unknown keys"):
        LearningState.from_json(legacy.replace('"iteration"', '"forgetting": [], "iteration"'))
    alpha = _alpha()
    learned = learner.learn(state, alpha, 3e-7 * alpha).state
    assert learned.forgetting == tuple(config.forgetting_factors())
