"""`piezo-ilc tables` and `piezo-ilc learn`, end to end on files."""

from __future__ import annotations

import io
import itertools
import json
import zipfile
from pathlib import Path

import numpy as np
import pytest

from piezo_ilc.service.cli.main import build_parser, main
from piezo_ilc.service.learning import (
    Learner,
    LearningConfig,
    RateAwareState,
    nominal_tables,
)
from tests.learning.helpers import step_profile_alpha, table_following_positions

C_TRUE = 3.3e-9  # the plant's shear gain: 10 % above ĉ, so a slope is learned too
METRES_PER_COUNT = 0.5e-6 / 4096
HEADER = "alpha_rad,c1_V,c2_V,s1_V,s2_V,contact1,contact2"
RATE_HZ = 10_000.0
QUANTISATION_FLOOR = 0.05e-9  # RMS(e_td) of counts of 0.122 nm, with margin


def _disturbance(alpha: np.ndarray) -> np.ndarray:
    return 2e-8 * np.sin(alpha + 0.3) + 6e-9 * np.cos(2 * alpha) + 2e-9 * np.sin(9 * alpha - 1.0)


def _read_tables(path: Path) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    with path.open() as handle:
        assert handle.readline().strip() == HEADER
        data = np.loadtxt(handle, delimiter=",")
    return data[:, 0], data[:, 1:5].T, data[:, 5:7].T.astype(bool)


def _save(out: Path, t: np.ndarray, alpha: np.ndarray, y: np.ndarray) -> None:
    if out.suffix == ".npz":
        np.savez(out, t=t, alpha=alpha, position=y)
    else:
        np.savetxt(out, np.column_stack([t, alpha, y]), delimiter=",",
                   header="t_s,alpha_rad,position_m", comments="", fmt="%.17g")


def _record_trial(tables_csv: Path, out: Path, f_alpha: float, offset: float = 0.0,
                  duration_s: float = 1.5) -> None:
    """A constant-f_α trial on a plant that only follows the exported tables: 10 kHz,
    quantised encoder, any position offset."""
    _, volts, _ = _read_tables(tables_csv)
    t = np.arange(round(duration_s * RATE_HZ)) / RATE_HZ
    alpha = 0.8 + 2 * np.pi * f_alpha * t
    y = table_following_positions(volts, alpha, C_TRUE, _disturbance) + offset
    _save(out, t, alpha, np.round(y / METRES_PER_COUNT) * METRES_PER_COUNT)


def _rms_etd(capsys: pytest.CaptureFixture[str]) -> float:
    out = capsys.readouterr().out
    line = next(line for line in out.splitlines() if "rms trend deviation" in line)
    return float(line.split()[-2])


def test_tables_writes_the_nominal_csv(tmp_path: Path) -> None:
    out = tmp_path / "lut.csv"
    assert main(["tables", "-o", str(out), "--table-length", "512"]) == 0
    alpha, volts, contact = _read_tables(out)
    nominal = nominal_tables(table_length=512)
    np.testing.assert_allclose(alpha, 2 * np.pi * np.arange(512) / 512, rtol=0, atol=0)
    np.testing.assert_array_equal(volts, nominal.volts)
    np.testing.assert_array_equal(contact, nominal.contact)


@pytest.mark.timeout(180)
@pytest.mark.parametrize("suffix", [".csv", ".npz"])
def test_learn_reduces_trend_deviation_at_every_frequency(
    tmp_path: Path, capsys: pytest.CaptureFixture[str], suffix: str
) -> None:
    config = tmp_path / "learning.toml"
    config.write_text("[learning]\nharmonics = 30\ngain_ratio = 1.0\n")
    state = tmp_path / "state.json"
    lut = tmp_path / "lut.csv"
    history: dict[float, list[float]] = {}
    for trial, f_alpha in enumerate([1.0, 10.0, 21.0, 17.0] * 3):
        args = ["tables", "-o", str(lut), "--config", str(config), "--f-alpha", str(f_alpha)]
        if state.exists():
            args += ["--state", str(state)]
        assert main(args) == 0
        recording = tmp_path / f"trial{trial}{suffix}"
        _record_trial(lut, recording, f_alpha, offset=1e-3 * trial - 4e-4)
        capsys.readouterr()
        assert main(["learn", str(recording), "--state", str(state), "--config", str(config)]) == 0
        history.setdefault(f_alpha, []).append(_rms_etd(capsys))
    learned = RateAwareState.from_json(state.read_text())
    assert learned.iteration == 12
    assert [k.frequency_hz for k in learned.knots] == [1.0, 10.0, 17.0, 21.0]
    assert all(k.updates == 3 for k in learned.knots)
    print("rms e_td per frequency [m]:", history)
    first = history[1.0][0]
    assert first > 5e-9  # the nominal tables
    for runs in history.values():  # the other frequencies start from the 1 Hz knot
        for before, after in itertools.pairwise(runs):
            # halved per trial (γĉ = 1, c = 1.1ĉ) down to the encoder's quantisation, 0.035 nm
            assert after < max(0.6 * before, QUANTISATION_FLOOR), runs
        assert runs[-1] < 0.05 * first, runs


def test_a_stepped_recording_updates_a_knot_per_step(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    t, alpha = step_profile_alpha((1.0, 10.0, 21.0, 17.0), 1.2, alpha0=0.3)
    volts = nominal_tables().volts
    y = table_following_positions(volts, alpha, C_TRUE, _disturbance)
    recording = tmp_path / "stepped.npz"
    _save(recording, t, alpha, y)
    state = tmp_path / "state.json"
    assert main(["learn", str(recording), "--state", str(state), "--harmonics", "20"]) == 0
    out = capsys.readouterr().out
    assert out.count(" Hz        rms error") == 4  # metrics per step frequency
    assert out.count("created") == 4
    knots = RateAwareState.from_json(state.read_text()).knots
    assert [k.frequency_hz for k in knots] == [1.0, 10.0, 17.0, 21.0]


def test_tables_defaults_to_a_single_knot_and_needs_a_frequency_with_two(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    lut, state = tmp_path / "lut.csv", tmp_path / "state.json"
    assert main(["tables", "-o", str(lut), "--harmonics", "10"]) == 0
    trial = tmp_path / "trial.csv"
    _record_trial(lut, trial, 5.0)
    assert main(["learn", str(trial), "--state", str(state), "--harmonics", "10"]) == 0
    capsys.readouterr()
    # the README's command: one knot, its tables
    single = tmp_path / "single.csv"
    assert main(["tables", "--state", str(state), "-o", str(single), "--harmonics", "10"]) == 0
    assert "at 5 Hz (the state's only knot)" in capsys.readouterr().out
    assert main(["tables", "-o", str(lut), "--state", str(state), "--harmonics", "10",
                 "--f-alpha", "5"]) == 0
    assert single.read_text() == lut.read_text()
    _record_trial(lut, trial, 10.0)
    assert main(["learn", str(trial), "--state", str(state), "--harmonics", "10"]) == 0
    capsys.readouterr()
    assert main(["tables", "-o", str(lut), "--state", str(state), "--harmonics", "10"]) == 2
    assert "holds tables at 5, 10 Hz: give --f-alpha" in capsys.readouterr().err
    for f_alpha in ("5", "40", "-5"):  # the knot; beyond it; walking back (mirrored)
        assert main(["tables", "-o", str(lut), "--state", str(state), "--harmonics", "10",
                     "--f-alpha", f_alpha]) == 0
        _, volts, _ = _read_tables(lut)
        assert not np.allclose(volts, nominal_tables().volts)


def test_refused_trial_leaves_the_state_file_untouched(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    state = tmp_path / "state.json"
    lut = tmp_path / "lut.csv"
    assert main(["tables", "-o", str(lut), "--harmonics", "10"]) == 0
    good = tmp_path / "good.csv"
    _record_trial(lut, good, 10.0)
    assert main(["learn", str(good), "--state", str(state), "--harmonics", "10"]) == 0
    before = state.read_bytes()
    short = tmp_path / "short.csv"  # 40 samples at 10 Hz: far fewer than the 84 needed
    _record_trial(lut, short, 10.0, duration_s=0.004)
    capsys.readouterr()
    assert main(["learn", str(short), "--state", str(state), "--harmonics", "10"]) == 1
    err = capsys.readouterr().err
    assert "TooFewSamples" in err and "84 needed" in err
    assert state.read_bytes() == before
    bad_header = tmp_path / "bad.csv"
    bad_header.write_text("time,alpha,pos\n0,0,0\n")
    assert main(["learn", str(bad_header), "--state", str(state), "--harmonics", "10"]) == 2
    assert "header must be t_s,alpha_rad,position_m" in capsys.readouterr().err
    # a state learned with another basis is refused, not overwritten
    assert main(["learn", str(good), "--state", str(state), "--harmonics", "12"]) == 2
    assert "does not match" in capsys.readouterr().err
    assert state.read_bytes() == before
    assert list(tmp_path.glob(".state.json.*")) == []  # no temporary files left behind


def test_bad_configuration_is_reported(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    config = tmp_path / "c.toml"
    config.write_text("[learning]\nlearning_gain = 1e9\n")
    assert main(["tables", "-o", str(tmp_path / "x.csv"), "--config", str(config)]) == 2
    err = capsys.readouterr().err
    assert "0 < γ·ĉ < 2" in err and "Value error" not in err
    assert not (tmp_path / "x.csv").exists()


def _bomb(path: Path) -> None:
    """An .npz whose arrays claim 400 million samples (a few hundred kB compressed)."""
    with zipfile.ZipFile(path, "w", zipfile.ZIP_DEFLATED) as archive:
        for name in ("t", "alpha", "position"):
            with archive.open(f"{name}.npy", "w", force_zip64=True) as member:
                header = io.BytesIO()
                np.lib.format.write_array_header_1_0(
                    header, {"descr": "<f8", "fortran_order": False, "shape": (400_000_000,)}
                )
                member.write(header.getvalue() + bytes(1 << 20))


def test_every_malformed_input_is_one_line_and_exit_2(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    lut = tmp_path / "lut.csv"
    assert main(["tables", "-o", str(lut), "--harmonics", "5"]) == 0
    good = tmp_path / "good.npz"
    _record_trial(lut, good, 10.0)
    with np.load(good) as archive:
        t, alpha, y = archive["t"], archive["alpha"], archive["position"]
    rng = np.random.default_rng(3)
    cases: dict[str, tuple[list[str], str]] = {}

    def trial(name: str, expected: str, **arrays: np.ndarray) -> None:
        path = tmp_path / name
        np.savez(path, **{"t": t, "alpha": alpha, "position": y, **arrays})
        cases[name] = (["learn", str(path)], expected)

    npy = tmp_path / "plain.npz"
    np.save(tmp_path / "plain.npy", t)
    (tmp_path / "plain.npy").rename(npy)
    cases["npy"] = (["learn", str(npy)], "single .npy array, not an .npz archive")
    trial("structured.npz", "must hold plain numbers", t=np.zeros(4, dtype=[("a", "<f8")]))
    _bomb(tmp_path / "bomb.npz")
    cases["bomb"] = (["learn", str(tmp_path / "bomb.npz")], "at most 20000000 samples")
    trial("nan-time.npz", "time is NaN", t=np.where(np.arange(t.size) == 7, np.nan, t))
    trial("backwards-time.npz", "time does not increase", t=t[::-1].copy())
    trial("reversed-alpha.npz", "moves against alpha", alpha=alpha[::-1].copy())
    trial("random-alpha.npz", "alpha reverses", alpha=rng.permutation(alpha))
    trial("micrometres.npz", "positions look like micrometres", position=y * 1e6)
    trial("milliseconds.npz", "is the time column in seconds?", t=t * 1e3)
    garbage = tmp_path / "garbage.csv"
    garbage.write_text("t_s,alpha_rad,position_m\n0,abc,1\n")
    cases["garbage"] = (["learn", str(garbage)], "cannot read the trial")
    random_state = tmp_path / "random.json"
    random_state.write_bytes(rng.bytes(4000))
    cases["random state"] = (
        ["learn", str(good), "--state", str(random_state)], "not a learning state"
    )
    nested = tmp_path / "nested.json"
    nested.write_text("[" * 200_000)
    cases["nested state"] = (
        ["tables", "-o", str(lut), "--state", str(nested), "--f-alpha", "1"], "nested too deeply"
    )
    config = tmp_path / "random.toml"
    config.write_bytes(rng.bytes(700))
    cases["random config"] = (["tables", "-o", str(lut), "--config", str(config)], "")
    cases["huge rbf count"] = (
        ["tables", "-o", str(lut), "--rbf-count", "10000000"], "rbf_count 10000000 is not ≤"
    )
    cases["nan option"] = (["tables", "-o", str(lut), "--gain-ratio", "nan"], "gain_ratio")
    for name, (args, expected) in cases.items():
        if args[0] == "learn" and "--state" not in args:
            args = [*args, "--state", str(tmp_path / "never.json")]
        capsys.readouterr()
        assert main([*args, "--harmonics", "5"]) == 2, name
        err = capsys.readouterr().err
        assert err.count("\n") == 1 and "Traceback" not in err, (name, err)
        assert expected in err, (name, err)
    assert not (tmp_path / "never.json").exists()


def test_a_single_table_state_is_refused_by_name_or_converted(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    config = LearningConfig(harmonics=5)
    learner = Learner(config)
    single = learner.initial_state()
    old = tmp_path / "old.json"
    old.write_text(single.to_json())
    lut = tmp_path / "lut.csv"
    assert main(["tables", "-o", str(lut), "--harmonics", "5"]) == 0
    trial = tmp_path / "trial.csv"
    _record_trial(lut, trial, 10.0)
    capsys.readouterr()
    assert main(["learn", str(trial), "--state", str(old), "--harmonics", "5"]) == 2
    assert "single-table learning state" in capsys.readouterr().err
    assert json.loads(old.read_text())["version"] == 2  # untouched
    assert main(["learn", str(trial), "--state", str(old), "--harmonics", "5",
                 "--from-single-table", "10"]) == 0
    converted = RateAwareState.from_json(old.read_text())
    assert [k.frequency_hz for k in converted.knots] == [10.0]


def test_learning_settings_come_from_a_daemon_configuration(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    daemon = tmp_path / "daemon.toml"
    daemon.write_text(
        "[ledger]\npath = 'x.db'\n"
        "[[actuators]]\nname = 'x'\n[actuators.learning]\nharmonics = 7\n"
        "[[actuators]]\nname = 'y'\n[actuators.learning]\nharmonics = 9\n"
    )
    lut = tmp_path / "lut.csv"
    assert main(["tables", "-o", str(lut), "--config", str(daemon)]) == 2
    assert "choose one with --actuator NAME" in capsys.readouterr().err
    assert main(["tables", "-o", str(lut), "--config", str(daemon), "--actuator", "z"]) == 2
    assert "no actuator 'z' (it has: x, y)" in capsys.readouterr().err
    trial = tmp_path / "trial.csv"
    assert main(["tables", "-o", str(lut), "--config", str(daemon), "--actuator", "y"]) == 0
    _record_trial(lut, trial, 10.0)
    state = tmp_path / "state.json"
    assert main(["learn", str(trial), "--state", str(state), "--config", str(daemon),
                 "--actuator", "y"]) == 0
    assert RateAwareState.from_json(state.read_text()).basis == ("fourier(9)", "slope")


def test_help_names_every_value_in_plain_words() -> None:
    parser = build_parser()
    actions = parser._subparsers._group_actions[0].choices  # type: ignore[union-attr]
    for command in ("tables", "learn"):
        text = actions[command].format_help()
        assert "SET_" not in text
        for action in actions[command]._actions:
            assert action.help, (command, action.option_strings)
