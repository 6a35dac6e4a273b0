"""`piezo-ilc demo`: a shortened campaign in the default suite, the full one as slow."""

from __future__ import annotations

import os
import subprocess
import sys
from pathlib import Path

import pytest

from piezo_ilc.service.cli.main import main
from piezo_ilc.service.report import load_report_data
from tests.operator.rig import REPO

PNG_MAGIC = b"\x89PNG\r\n\x1a\n"


@pytest.mark.timeout(180)
def test_short_demo_learns_and_writes_a_report(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    out = tmp_path / "run"
    code = main(["demo", "--out", str(out), "--trials", "3", "--frequencies", "10", "--no-live"])
    printed = capsys.readouterr().out
    assert code == 0, printed
    assert f"report: {out / 'report.png'}" in printed
    assert "trial messages received over Zenoh: 3 (malformed: 0)" in printed
    assert (out / "report.png").read_bytes()[:8] == PNG_MAGIC
    assert (out / "demo-config.json").is_file()
    data = load_report_data(out / "ledger.sqlite3")
    assert data.trial_numbers == [0, 1, 2]
    assert data.rms_trend_deviation[-1] < data.rms_trend_deviation[0]


@pytest.mark.slow
@pytest.mark.timeout(900)
def test_full_demo_from_the_command_line(tmp_path: Path) -> None:
    """The README's first command: the default campaign, report in runs/demo-<time>/."""
    result = subprocess.run(
        [sys.executable, "-m", "piezo_ilc.service.cli.main", "demo", "--no-live"],
        cwd=tmp_path,
        capture_output=True,
        text=True,
        timeout=840,
        env={**os.environ, "PYTHONPATH": str(REPO)},
    )
    assert result.returncode == 0, result.stdout[-3000:] + result.stderr[-3000:]
    reports = list((tmp_path / "runs").glob("demo-*/report.png"))
    assert len(reports) == 1 and reports[0].read_bytes()[:8] == PNG_MAGIC
    data = load_report_data(reports[0].with_name("ledger.sqlite3"))
    assert len(data.trial_numbers) == 20
    first, last = data.rms_trend_deviation[0], data.rms_trend_deviation[-4:].max()
    assert last < first / 3, (first, last)
