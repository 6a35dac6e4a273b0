"""The PNG report, from a ledger written through the ledger's own API."""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np
import pytest

from piezo_ilc.service.api.models import TrialMetricsPayload
from piezo_ilc.service.learning import Learner, trial_metrics
from piezo_ilc.service.learning_config import LearningSettings
from piezo_ilc.service.ledger import (
    Ledger,
    NewState,
    RawSamples,
    StateSource,
    TrialEntry,
    TrialVerdict,
)
from piezo_ilc.service.report import (
    DEFAULT_METRES_PER_COUNT,
    ReportError,
    build_report,
    load_report_data,
    noise_floor_m,
    summary_lines,
)

PNG_MAGIC = b"\x89PNG\r\n\x1a\n"
TRIALS = 4


def disturbed_trial(frequency_hz: float, seed: int, correction: float) -> RawSamples:
    """A mover with an alpha-periodic disturbance, partly corrected, sampled at 10 kHz."""
    rng = np.random.default_rng(seed)
    time_s = np.arange(0, 0.5, 1e-4)
    alpha = 2 * np.pi * frequency_hz * time_s + 0.3
    disturbance = (1 - correction) * 20e-9 * np.sin(alpha) + 1e-9 * rng.standard_normal(alpha.size)
    position = 3e-7 * alpha + disturbance
    counts = np.round(position / DEFAULT_METRES_PER_COUNT).astype(np.int64)
    return RawSamples(time_s, alpha, counts)


def write_ledger(path: Path, retention: int = 50, campaigns: int = 1) -> list[float]:
    """TRIALS trials in ``campaigns`` campaigns; returns the RMS(e_td) stored for each."""
    settings = LearningSettings(harmonics=5)
    learner = Learner(settings.to_config())
    state = learner.initial_state()
    ledger = Ledger(path, raw_sample_retention_trials=retention)
    stored = []
    try:
        campaign = ledger.start_campaign("x", TRIALS, "{}")
        ledger.save_state(
            "x",
            campaign.id,
            NewState(0, state.to_json(), settings.model_dump_json(), StateSource.INITIAL),
        )
        per_campaign = TRIALS // campaigns
        for index in range(TRIALS):
            if index and index % per_campaign == 0:
                campaign = ledger.start_campaign("x", TRIALS, "{}")
            raw = disturbed_trial([2.0, 10.0][index % 2], index, correction=index / TRIALS)
            position = raw.counts * DEFAULT_METRES_PER_COUNT
            outcome = learner.learn(state, raw.alpha, position)
            error = 3e-7 * (raw.alpha - raw.alpha[0]) - (position - position[0])
            metrics = trial_metrics(raw.alpha, error)
            stored.append(metrics.rms_trend_deviation)
            state = outcome.state
            entry = TrialEntry(
                campaign_id=campaign.id,
                actuator="x",
                trial_index=index,
                iteration=index,
                ran_state_id=None,
                table_crc32=None,
                profile="constant",
                profile_json="{}",
                mean_step_frequency_hz=[2.0, 10.0][index % 2],
                samples_received=raw.alpha.size,
                samples_lost=0,
                metrics=TrialMetricsPayload(
                    rms_error_m=metrics.rms_error,
                    rms_trend_deviation_m=metrics.rms_trend_deviation,
                    slope=metrics.slope,
                    max_abs_error_m=metrics.max_abs_error,
                    sample_count=metrics.sample_count,
                    alpha_coverage_rad=metrics.alpha_coverage,
                ),
                verdict=TrialVerdict.LEARNED,
                reason=None,
                started_unix_s=0.0,
                finished_unix_s=1.0,
            )
            ledger.record_trial(
                entry,
                NewState(state.iteration, state.to_json(), settings.model_dump_json()),
                raw,
                campaign_finished=(index + 1) % per_campaign == 0,
            )
    finally:
        ledger.close()
    return stored


def test_report_draws_the_ledger(tmp_path: Path) -> None:
    ledger = tmp_path / "ledger.sqlite3"
    stored = write_ledger(ledger)
    data = load_report_data(ledger)
    assert data.actuator == "x" and data.trial_numbers == list(range(1, TRIALS + 1))
    np.testing.assert_allclose(data.rms_trend_deviation, stored, rtol=1e-12)
    np.testing.assert_allclose(data.frequency_hz, [2.0, 10.0, 2.0, 10.0], rtol=0)
    assert [s.index for s in data.series] == [1, 3, 4]  # first, middle, last (from 1)
    assert [s.label for s in data.series] == ["trial 1", "trial 3", "trial 4"]
    for series in data.series:
        # The report recomputes e_td from the raw counts: same RMS as the stored metric.
        rms = math.sqrt(float(np.mean(series.trend_deviation**2)))
        assert rms == pytest.approx(stored[series.index - 1], rel=1e-9)
    assert data.learned_iteration == TRIALS
    assert data.learned_volts is not None and data.nominal_volts is not None
    assert not np.allclose(data.learned_volts[2:], data.nominal_volts[2:], atol=1e-6)
    np.testing.assert_allclose(data.learned_volts[:2], data.nominal_volts[:2], atol=1e-9)
    assert data.contact is not None and data.contact.shape == (2, data.nominal_volts.shape[1])

    png = build_report(ledger, tmp_path / "out" / "report.png", trials=[1])
    assert png.read_bytes()[:8] == PNG_MAGIC and png.stat().st_size > 20_000


def test_report_errors_are_specific(tmp_path: Path) -> None:
    with pytest.raises(ReportError, match="no ledger"):
        load_report_data(tmp_path / "missing.sqlite3")
    empty = tmp_path / "empty.sqlite3"
    Ledger(empty).close()
    with pytest.raises(ReportError, match="no trials yet"):
        load_report_data(empty)
    not_sqlite = tmp_path / "junk.sqlite3"
    not_sqlite.write_bytes(b"this is not a database" * 100)
    with pytest.raises(ReportError, match="not a readable ledger"):
        load_report_data(not_sqlite)
    ledger = tmp_path / "ledger.sqlite3"
    write_ledger(ledger, retention=2)
    with pytest.raises(ReportError, match="has no trials of 'y'"):
        load_report_data(ledger, actuator="y")
    with pytest.raises(ReportError, match=r"trial 9 does not exist \(1…4\)"):
        load_report_data(ledger, trials=[9])
    with pytest.raises(ReportError, match="trial 0 does not exist"):
        load_report_data(ledger, trials=[0])
    with pytest.raises(ReportError, match="trial 1 has no raw samples"):
        load_report_data(ledger, trials=[1])
    assert [s.index for s in load_report_data(ledger).series] == [3, 4]


def test_report_cli(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    from piezo_ilc.service.cli.main import main

    ledger = tmp_path / "ledger.sqlite3"
    write_ledger(ledger)
    out = tmp_path / "r.png"
    assert main(["report", str(ledger), "--out", str(out), "--trials", "1,4"]) == 0
    assert out.read_bytes()[:8] == PNG_MAGIC
    assert main(["report", str(tmp_path / "nope.sqlite3")]) == 1
    import os

    here = os.getcwd()
    os.chdir(tmp_path)
    try:  # without --out: the current directory, and the output says so
        assert main(["report", str(ledger)]) == 0
    finally:
        os.chdir(here)
    assert (tmp_path / "report.png").read_bytes()[:8] == PNG_MAGIC
    printed = capsys.readouterr().out
    assert f"report: {tmp_path / 'report.png'} (the current directory: --out PNG" in printed
    assert main(["report", str(ledger), "--trials", "a,b"]) == 2


def test_report_states_the_result_and_marks_campaigns(tmp_path: Path) -> None:
    ledger = tmp_path / "ledger.sqlite3"
    stored = write_ledger(ledger, campaigns=2)
    data = load_report_data(ledger)
    assert len(set(data.campaign_ids)) == 2
    assert data.campaign_ids[0] != data.campaign_ids[TRIALS // 2]
    # The synthetic trials carry 1 nm of white noise: the floor estimate finds it.
    assert noise_floor_m(data.series[-1]) == pytest.approx(1e-9, rel=0.1)
    first, latest, counts = summary_lines(data)
    assert first.startswith(f"RMS(e_td): trial 1 {stored[0] * 1e9:.2f} nm → trial 4")
    assert data.series[0].label == "trial 1 (campaign 1 trial 1)"
    assert data.series[-1].label == "trial 4 (campaign 2 trial 4)"  # as written above
    assert "noise floor ≈ 1.0" in first
    assert latest.startswith("latest RMS(e) per f_α: 2 Hz ") and ", 10 Hz " in latest
    assert counts == "4 trials in 2 campaign(s), 0 update(s) refused"
    png = build_report(ledger, tmp_path / "report.png")
    assert png.read_bytes()[:8] == PNG_MAGIC


def test_report_contact_regions_are_disjoint_and_each_in_the_legend() -> None:
    from piezo_ilc.service.report import CONTACT_SHADES, contact_regions

    contact = np.array([[1, 1, 0, 0, 1], [0, 1, 1, 0, 1]], dtype=bool)
    one, two, both = contact_regions(contact)
    assert one.tolist() == [True, False, False, False, False]
    assert two.tolist() == [False, False, True, False, False]
    assert both.tolist() == [False, True, False, False, True]
    assert [text for _, text in CONTACT_SHADES][-1] == "both groups in contact"


def test_report_draws_moves_and_operation_windows(tmp_path: Path) -> None:
    import matplotlib

    matplotlib.use("Agg")
    from piezo_ilc.service.report import MoveSummary, render_report

    ledger = tmp_path / "ledger.sqlite3"
    write_ledger(ledger)
    data = load_report_data(ledger)
    assert data.window_frequency_hz.size == 0  # campaign trials only in this ledger
    moves = [MoveSummary(20e-6, 0.8e-9, 3e-9, 0.05), MoveSummary(-40e-6, 1.1e-9, 0.0, math.nan)]
    drawn: dict[str, list[str]] = {}
    import matplotlib.figure

    original = matplotlib.figure.Figure.savefig

    def capture(fig: matplotlib.figure.Figure, *args: object, **kwargs: object) -> None:
        for ax in fig.axes:
            drawn[ax.get_title()] = [t.get_text() for t in ax.get_xticklabels()] + [
                h for h in ax.get_legend_handles_labels()[1]]
            if ax.get_legend() is not None:
                drawn[ax.get_title()] += [t.get_text() for t in ax.get_legend().get_texts()]
        original(fig, *args, **kwargs)

    matplotlib.figure.Figure.savefig = capture  # type: ignore[method-assign]
    try:
        import dataclasses

        render_report(dataclasses.replace(data, moves=moves), tmp_path / "r.png")
    finally:
        matplotlib.figure.Figure.savefig = original  # type: ignore[method-assign]
    panel = drawn["(g) moves: final RMS and overshoot per target"]
    assert "+20" in panel and "-40" in panel and "did not settle" in panel, panel
    shear = drawn["(e) shear waveform s1"]
    assert {"group 1 only in contact", "group 2 only in contact",
            "both groups in contact"} <= set(shear), shear
    assert "(h) operation: RMS per window walked in moves" in drawn
