"""The named experiments: registry, CLI, short versions by default, full runs when slow."""

from __future__ import annotations

import csv
from pathlib import Path

import numpy as np
import pytest

from piezo_ilc.service.cli.main import main
from piezo_ilc.service.experiments import compare, fig10, fig13, robustness
from piezo_ilc.service.experiments.errors import UnknownExperiment
from piezo_ilc.service.experiments.registry import (
    EXPERIMENTS,
    ExperimentOptions,
    get_experiment,
    run_experiment,
)


def _rows(path: Path) -> list[dict[str, str]]:
    with path.open() as handle:
        return list(csv.DictReader(handle))


def test_registry_and_list(capsys: pytest.CaptureFixture[str]) -> None:
    assert set(EXPERIMENTS) == {
        "fig7", "fig10", "fig12", "fig13", "rate", "compare", "robustness"
    }
    with pytest.raises(UnknownExperiment) as caught:
        get_experiment("fig99")
    assert isinstance(caught.value, LookupError)
    assert main(["experiment", "list"]) == 0
    listed = capsys.readouterr().out
    assert all(name in listed for name in EXPERIMENTS)


def test_cli_rejects_an_unknown_name() -> None:
    with pytest.raises(SystemExit) as caught:
        main(["experiment", "fig99"])
    assert caught.value.code == 2


def test_cli_reports_a_bad_actuator(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    code = main(["experiment", "fig7", "--actuator", str(tmp_path / "missing.toml"),
                 "--out", str(tmp_path)])
    assert code == 2
    assert "cannot load actuator" in capsys.readouterr().err


def test_fig7_through_the_cli_writes_csv_and_png(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    assert main(["experiment", "fig7", "--seed", "3", "--out", str(tmp_path)]) == 0
    out = capsys.readouterr().out
    assert "seed 3" in out
    rows = _rows(tmp_path / "fig7.csv")
    assert [float(r["f_alpha_hz"]) for r in rows] == pytest.approx([1.0, np.pi, 2 * 6**0.5, 8.0])
    assert min(float(r["min_correlation_alpha"]) for r in rows) > 0.9
    assert max(float(r["max_abs_correlation_time"]) for r in rows) < 0.5
    assert (tmp_path / "fig7.png").stat().st_size > 10_000


def test_schedules_are_the_papers() -> None:
    sets = compare.schedules()
    assert sets["constant 10 Hz"] == [10.0] * 21
    varying = sets["varying 1-21 Hz"]
    assert varying[:5] == [1.0] * 5 and varying[5:10] == [10.0] * 5
    assert varying[10:15] == [21.0] * 5 and varying[15:20] == [17.0] * 5 and varying[20] == 1.0


def test_short_comparison_supports_its_conclusions() -> None:
    short = {"constant 10 Hz": [10.0] * 5, "varying 10-17 Hz": [10.0] * 4 + [17.0] * 2}
    cells = compare.run_cells(["default"], seed=4, duration_s=0.4, schedule_set=short)
    assert [c.schedule_name for c in cells] == list(short)
    assert [c.method for c in cells[0].campaigns] == list(compare.METHOD_ORDER)
    # trial 0 runs the nominal tables for every method: same seed, same noise, same figure
    assert len({c.figures[0].rms_trend_deviation for c in cells[1].campaigns}) == 1
    table = compare.summary_table(cells)
    assert table.count("\n") == 2 + 2 * len(compare.METHOD_ORDER) - 1
    failed = [c for c in compare.conclusions(cells) if not c.holds]
    assert not failed, failed


def test_short_fig10_campaign_keeps_the_fig11_trials() -> None:
    _, campaign = fig10.learn_campaign("default", seed=1, trial_count=7, duration_s=1.1,
                                       keep_trials=(0, 5))
    assert sorted(campaign.snapshots) == [0, 5]
    assert campaign.series("f_alpha_hz").tolist() == [1.0] * 5 + [10.0] * 2
    ratios = campaign.floor_ratios()
    assert ratios[0] > 4.0 and np.all(ratios[1:] < 1.6)
    # the rate-dependent slope change: RMS(e) jumps when f_α changes, e_td does not
    rms_error = campaign.series("rms_error")
    assert rms_error[5] > 10.0 * rms_error[4]
    assert campaign.next_tables_volts is not None


def test_guard_catches_only_the_diverging_gain() -> None:
    runs = robustness.gain_study("default", seed=2, trial_count=6, duration_s=0.3)
    by_gamma_c = {round(r.gamma_c, 2): r for r in runs}
    assert sorted(by_gamma_c) == [0.5, 0.83, 1.25, 1.67, 2.5]
    assert by_gamma_c[2.5].guard_trip_trial is not None
    assert "RMS(e_td) grew" in by_gamma_c[2.5].guard_reason
    for gamma_c in (0.5, 0.83, 1.25, 1.67):
        assert by_gamma_c[gamma_c].guard_trip_trial is None
    diverging = by_gamma_c[2.5].campaign.floor_ratios()
    assert diverging[3] > 3.0 * diverging[1]


def test_short_fig13_learning_absorbs_the_hysteresis() -> None:
    _, results = fig13.campaigns("stiff-hysteretic", seed=0, trial_count=3, duration_s=1.1)
    by_name = {c.method: c.floor_ratios() for c in results}
    assert by_name["nominal+hysteresis-FF"][0] < by_name["nominal"][0]
    assert by_name["learning"][2] < 1.6 and by_name["learning+hysteresis-FF"][2] < 1.6


@pytest.mark.slow
@pytest.mark.timeout(900)
@pytest.mark.parametrize("seed", [0, 1])
def test_full_comparison_conclusions_hold_for_two_seeds(seed: int) -> None:
    cells = compare.run_cells(["default", "stiff-hysteretic"], seed=seed)
    failed = [c for c in compare.conclusions(cells) if not c.holds]
    assert not failed, failed
    for cell in cells:
        order = compare.ranking(cell)
        assert order[-1] == "nominal", (cell.schedule_name, order)
        assert set(order[-3:-1]) == set(compare.TIME_METHODS), (cell.schedule_name, order)
        assert set(order[:5]) == set(compare.ALPHA_METHODS), (cell.schedule_name, order)


@pytest.mark.slow
@pytest.mark.timeout(900)
@pytest.mark.parametrize("name", ["fig10", "fig12", "fig13", "rate", "robustness"])
def test_each_experiment_writes_its_csv_and_png(name: str, tmp_path: Path) -> None:
    result = run_experiment(name, ExperimentOptions(seed=1, out_dir=tmp_path))
    assert result.csv_paths and result.png_paths
    for path in [*result.csv_paths, *result.png_paths]:
        assert path.is_file() and path.stat().st_size > 0
    assert _rows(result.csv_paths[0])
    assert result.summary
