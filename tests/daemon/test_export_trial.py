"""The offline loop closes on the daemon's own recordings: a short campaign on the simulated
board, `piezo-ilc export-trial` of one of its trials, `piezo-ilc learn` on the file."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from piezo_ilc.service.api.models import AxisState
from piezo_ilc.service.cli.main import main
from piezo_ilc.service.config import DEFAULT_METRES_PER_COUNT
from tests.rig import actuator, boards, daemon_config, running_daemon, wait_state


async def _short_campaign(tmp_path: Path) -> Path:
    with boards(1, seed=5) as (channel, _):
        config = daemon_config(tmp_path, [actuator("x", channel, autostart=True, campaign={
            "trials": 2, "step_frequencies_hz": [10.0], "cycles_per_trial": 3})])
        async with running_daemon(config) as (daemon, recorder):
            axis = daemon.axes["x"]
            await wait_state(axis, AxisState.IDLE, AxisState.FAULT, AxisState.PAUSED)
            assert axis.state is AxisState.IDLE, axis.reason
            assert [t.trial_number for t in recorder.trials_of("x")] == [1, 2]
    return Path(config.ledger.path)


async def test_an_exported_trial_is_learned_from(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    ledger = await _short_campaign(tmp_path)
    out, state = tmp_path / "trial.npz", tmp_path / "state.json"

    assert main(["export-trial", str(ledger), "--trial", "2", "-o", str(out)]) == 0
    printed = capsys.readouterr().out
    assert "wrote trial 2 of campaign 1 (x," in printed, printed
    with np.load(out) as data:
        t, alpha, position = data["t"], data["alpha"], data["position"]
    assert t.ndim == alpha.ndim == position.ndim == 1 and t.size == alpha.size > 1000
    assert np.all(np.diff(t) > 0)  # board time, strictly increasing
    assert alpha[-1] - alpha[0] == pytest.approx(3 * 2 * np.pi, rel=0.1)  # 3 cycles
    steps = np.unique(np.round(np.diff(position) / DEFAULT_METRES_PER_COUNT))
    assert np.allclose(steps, np.round(steps))  # whole counts, in metres

    assert main(["learn", str(out), "--state", str(state)]) == 0
    learned = capsys.readouterr().out
    assert "10 Hz" in learned and state.is_file(), learned
    # the knot is the trial's frequency, so `tables` needs no --f-alpha
    assert main(["tables", "--state", str(state), "-o", str(tmp_path / "lut.csv")]) == 0
    assert "(the state's only knot)" in capsys.readouterr().out


async def test_export_trial_refuses_clearly(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    ledger = await _short_campaign(tmp_path)
    out = str(tmp_path / "t.npz")
    cases = [
        (["--trial", "3"], 1, "has no trial 3 of 'x'"),
        (["--trial", "0"], 2, "--trial counts from 1, got 0"),
        (["--trial", "1", "--campaign", "9"], 1, "has no trial 1 of 'x' in campaign 9"),
        (["--trial", "1", "--actuator", "y"], 1, "has no trials of 'y'"),
        (["--trial", "1", "--metres-per-count", "-1"], 2, "--metres-per-count must be in"),
    ]
    for extra, code, text in cases:
        assert main(["export-trial", str(ledger), *extra, "-o", out]) == code, extra
        err = capsys.readouterr().err
        assert err.count("\n") == 1 and text in err, (extra, err)
    assert main(["export-trial", str(tmp_path / "none.sqlite3"), "--trial", "1",
                 "-o", out]) == 2
    assert "no ledger at" in capsys.readouterr().err
    assert not _exists(out)


def _exists(path: str) -> bool:
    return Path(path).exists()
