"""`piezo-ilc tables` and `piezo-ilc learn`, end to end on files."""

from __future__ import annotations

import itertools
from pathlib import Path

import numpy as np
import pytest

from piezo_ilc.service.cli.main import main
from piezo_ilc.service.learning import LearningState, nominal_tables
from tests.learning.helpers import step_profile_alpha, table_following_positions

C_TRUE = 3.3e-9  # the plant's shear gain: 10 % above ĉ, so a slope is learned too
METRES_PER_COUNT = 0.5e-6 / 4096
HEADER = "alpha_rad,c1_V,c2_V,s1_V,s2_V,contact1,contact2"


def _disturbance(alpha: np.ndarray) -> np.ndarray:
    return 2e-8 * np.sin(alpha + 0.3) + 6e-9 * np.cos(2 * alpha) + 2e-9 * np.sin(9 * alpha - 1.0)


def _read_tables(path: Path) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    with path.open() as handle:
        assert handle.readline().strip() == HEADER
        data = np.loadtxt(handle, delimiter=",")
    return data[:, 0], data[:, 1:5].T, data[:, 5:7].T.astype(bool)


def _record_trial(tables_csv: Path, out: Path, offset: float) -> None:
    """A trial on a plant that only follows the exported tables: f_α 1, 10, 21, 17 Hz,
    10 kHz, quantised encoder, arbitrary position offset."""
    _, volts, _ = _read_tables(tables_csv)
    t, alpha = step_profile_alpha((1.0, 10.0, 21.0, 17.0), 0.6, alpha0=0.8)
    y = table_following_positions(volts, alpha, C_TRUE, _disturbance) + offset
    y = np.round(y / METRES_PER_COUNT) * METRES_PER_COUNT
    if out.suffix == ".npz":
        np.savez(out, t=t, alpha=alpha, position=y)
    else:
        np.savetxt(
            out,
            np.column_stack([t, alpha, y]),
            delimiter=",",
            header="t_s,alpha_rad,position_m",
            comments="",
            fmt="%.17g",
        )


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


@pytest.mark.timeout(120)
@pytest.mark.parametrize("suffix", [".csv", ".npz"])
def test_learn_reduces_trend_deviation_trial_after_trial(
    tmp_path: Path, capsys: pytest.CaptureFixture[str], suffix: str
) -> None:
    config = tmp_path / "learning.toml"
    config.write_text("[learning]\nharmonics = 30\ntable_length = 1024\n")
    state = tmp_path / "state.json"
    lut = tmp_path / "lut.csv"
    history = []
    for trial in range(5):
        args = ["tables", "-o", str(lut), "--config", str(config)]
        if state.exists():
            args += ["--state", str(state)]
        assert main(args) == 0
        recording = tmp_path / f"trial{trial}{suffix}"
        _record_trial(lut, recording, offset=1e-3 * trial - 4e-4)
        capsys.readouterr()
        assert main(["learn", str(recording), "--state", str(state), "--config", str(config)]) == 0
        history.append(_rms_etd(capsys))
        assert LearningState.from_json(state.read_text()).iteration == trial + 1
    print("rms e_td per trial [m]:", history)
    assert history[0] > 5e-9
    for before, after in itertools.pairwise(history):
        assert after < before, history
    assert history[-1] < 0.1 * history[0]


def test_refused_trial_leaves_the_state_file_untouched(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    state = tmp_path / "state.json"
    lut = tmp_path / "lut.csv"
    assert main(["tables", "-o", str(lut), "--harmonics", "10"]) == 0
    good = tmp_path / "good.csv"
    _record_trial(lut, good, 0.0)
    assert main(["learn", str(good), "--state", str(state), "--harmonics", "10"]) == 0
    before = state.read_bytes()
    short = tmp_path / "short.csv"
    short.write_text("t_s,alpha_rad,position_m\n0,0,0\n0.0001,0.01,3e-9\n0.0002,0.02,6e-9\n")
    capsys.readouterr()
    assert main(["learn", str(short), "--state", str(state), "--harmonics", "10"]) == 1
    assert "IncompleteCycleCoverage" in capsys.readouterr().err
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
    assert "0 < γ·ĉ < 2" in capsys.readouterr().err
    assert not (tmp_path / "x.csv").exists()


def test_corrupt_inputs_exit_2_with_the_reason(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    state = tmp_path / "state.json"
    state.write_text('{"format": "piezo-ilc/learning-state", "version": 1, "iteration": 1')
    lut = tmp_path / "lut.csv"
    assert main(["tables", "-o", str(lut), "--harmonics", "5"]) == 0
    good = tmp_path / "good.csv"
    _record_trial(lut, good, 0.0)
    capsys.readouterr()
    assert main(["learn", str(good), "--state", str(state), "--harmonics", "5"]) == 2
    assert "not valid JSON" in capsys.readouterr().err
    assert state.read_text().endswith('"iteration": 1')  # untouched
    npz = tmp_path / "partial.npz"
    np.savez(npz, t=np.zeros(3), alpha=np.zeros(3))
    fresh = tmp_path / "fresh.json"
    assert main(["learn", str(npz), "--state", str(fresh), "--harmonics", "5"]) == 2
    assert "missing arrays ['position']" in capsys.readouterr().err
    garbage = tmp_path / "garbage.csv"
    garbage.write_text("t_s,alpha_rad,position_m\n0,abc,1\n")
    assert main(["learn", str(garbage), "--state", str(fresh), "--harmonics", "5"]) == 2
    assert "cannot read trial" in capsys.readouterr().err
    nan = tmp_path / "nan.csv"
    nan.write_text("t_s,alpha_rad,position_m\n0,0,0\n1,nan,0\n2,7,0\n")
    assert main(["learn", str(nan), "--state", str(fresh), "--harmonics", "5"]) == 1
    assert "NonFiniteData" in capsys.readouterr().err
    assert not fresh.exists()
    assert main(["tables", "-o", str(lut), "--state", str(state), "--harmonics", "5"]) == 2
