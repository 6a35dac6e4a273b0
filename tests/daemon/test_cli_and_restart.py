"""`piezo-ilc daemon` exit codes, and restarts of the daemon on the same ledger."""

from __future__ import annotations

from pathlib import Path

import pytest

from piezo_ilc.service.api.models import AxisState
from piezo_ilc.service.cli.main import main
from piezo_ilc.service.daemon import Daemon
from piezo_ilc.service.errors import DaemonError
from tests.rig import Recorder, actuator, boards, daemon_config, wait_state


def test_bad_configuration_exits_2(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    path = tmp_path / "bad.toml"
    path.write_text('[[actuators]]\nname = "x"\nnode_idd = 3\n', encoding="utf-8")
    assert main(["daemon", "--config", str(path)]) == 2
    err = capsys.readouterr().err
    assert "actuators[0].node_idd" in err


def test_unreachable_bus_exits_3(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    path = tmp_path / "d.toml"
    path.write_text(
        f'zenoh_enabled = false\n[ledger]\npath = "{tmp_path / "l.db"}"\n'
        '[[actuators]]\nname = "x"\n[actuators.bus]\ninterface = "socketcan"\n'
        'channel = "nonexistent-can7"\n', encoding="utf-8")
    assert main(["daemon", "--config", str(path)]) == 3
    assert "cannot start" in capsys.readouterr().err


@pytest.mark.timeout(120)
async def test_restart_resumes_campaign_and_refuses_foreign_state(tmp_path: Path) -> None:
    with boards(1) as (channel, _):
        entry = actuator("x", channel, autostart=True, campaign={"trials": 4})
        config = daemon_config(tmp_path, [entry])
        recorder = Recorder()
        daemon = Daemon(config)
        daemon.add_observer(recorder)
        await daemon.start()
        axis = daemon.axes["x"]
        await wait_state(axis, AxisState.LEARNING)
        await wait_state(axis, AxisState.UPLOADING, AxisState.RUNNING)
        await daemon.stop()  # mid-campaign: the running trial is discarded
        assert axis.state is AxisState.STOPPED and axis.reason == "daemon shutting down"
        done = len(recorder.trials)
        assert 1 <= done < 4

        again = Daemon(config)
        again.add_observer(recorder)
        await again.start()  # autostart continues the unfinished campaign
        try:
            await wait_state(again.axes["x"], AxisState.IDLE, AxisState.FAULT,
                             AxisState.PAUSED)
            assert again.axes["x"].state is AxisState.IDLE
        finally:
            await again.stop()
        assert [t.trial_index for t in recorder.trials] == [0, 1, 2, 3]
        assert [t.iteration for t in recorder.trials] == [0, 1, 2, 3]
        assert len({t.campaign_id for t in recorder.trials}) == 1

    other = daemon_config(tmp_path, [actuator("x", "unused", learning={"harmonics": 20})])
    foreign = Daemon(other)
    with pytest.raises(DaemonError, match=r"axis x: .*basis"):
        await foreign.start()
    await foreign.stop()


@pytest.mark.timeout(120)
def test_daemon_process_with_zenoh_stops_cleanly_on_sigterm(tmp_path: Path) -> None:
    import signal
    import subprocess
    import sys
    import time

    from tests.conftest import free_tcp_port

    port = free_tcp_port()
    path = tmp_path / "d.toml"
    path.write_text(
        f'[ledger]\npath = "{tmp_path / "l.db"}"\n'
        f'[zenoh]\nlisten = ["tcp/127.0.0.1:{port}"]\n'
        '[[actuators]]\nname = "x"\n[actuators.bus]\ninterface = "virtual"\n'
        'channel = "sigterm-test"\n', encoding="utf-8")  # virtual bus, no board, no autostart
    log = tmp_path / "daemon.log"
    with log.open("wb") as out:
        process = subprocess.Popen(
            [sys.executable, "-m", "piezo_ilc.service.cli.main", "daemon", "--config", str(path)],
            cwd=Path(__file__).resolve().parents[2], stdout=out, stderr=subprocess.STDOUT)
        try:
            deadline = time.monotonic() + 90.0
            while "daemon started" not in log.read_text():
                assert process.poll() is None, log.read_text()
                assert time.monotonic() < deadline, log.read_text()
                time.sleep(0.05)
            time.sleep(0.5)  # the operator surface is attached right after the start line
            process.send_signal(signal.SIGTERM)
            code = process.wait(timeout=60)
        finally:
            if process.poll() is None:
                process.kill()
                process.wait()
    text = log.read_text()
    assert code == 0, text
    assert "level=info logger=piezo_ilc.service.daemon msg=\"daemon stopped\"" in text
    assert "Traceback" not in text
    assert "zenoh operator surface not available" not in text
